"""Cost of a per-example t-momentum training step against the batch step, vmapped over seeds.

One BC training step of the paper's policy (5 x [Linear 100, LayerNorm, ReLU], Gaussian head;
``atmom.bc.policy.Policy``) on a fixed batch of 32 (no sampling, no validation), ``--steps`` times
in one ``lax.scan``, vmapped over each count of ``--seeds``, in three variants:

- ``batch``: ``jax.value_and_grad`` of the batch-mean NLL, then ``atmom.at_adam`` (what training
  does today);
- ``per_example``: ``jax.vmap(jax.value_and_grad)`` of each example's NLL (per-example gradients,
  a leading batch axis of 32), then ``atmom.per_example_at_adam``, which weights and reduces them;
- ``per_example_mean``: the same per-example gradients averaged, then ``atmom.at_adam``: what the
  per-example gradients alone cost, so that ``per_example`` minus it is the transform's cost.

Sizes: ``qbchain`` (obs 12, act 4) and ``dclaw`` (obs 27, act 9). Runs unchanged on any JAX
backend. Reported: model-steps per second of wall time, the best of ``--repeats`` runs (the
variants' repeats alternate, so a change of load hits all of them alike; on a shared machine
contention only ever adds time), and the compile time::

    python benchmarks/per_example_step.py --seeds 1 64 512 --out per_example_step.json
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

import atmom
from atmom._io import atomic_write_bytes
from atmom.bc.policy import Policy, gaussian_nll

BATCH = 32
TASKS = {"qbchain": (12, 4), "dclaw": (27, 9)}
VARIANTS = ("batch", "per_example", "per_example_mean")


def _step_fn(policy: Policy, variant: str):
    """``(net, opt_state, x, y) -> (net, opt_state, loss)`` of one model."""

    def nll(net, x, y):  # mean over the leading axes of each example's NLL
        return jnp.mean(gaussian_nll(*policy.module.apply({"params": net}, x), y))

    tx = atmom.per_example_at_adam(1e-3) if variant == "per_example" else atmom.at_adam(1e-3)

    def step(net, state, x, y):
        if variant == "batch":
            loss, grads = jax.value_and_grad(nll)(net, x, y)
        else:
            losses, grads = jax.vmap(jax.value_and_grad(nll), in_axes=(None, 0, 0))(net, x, y)
            loss = jnp.mean(losses)
            if variant == "per_example_mean":
                # Materialised as the transform needs them; else XLA folds the mean of the
                # per-example gradients back into the batch gradient.
                grads = jax.tree.map(lambda g: jnp.mean(g, axis=0),
                                     jax.lax.optimization_barrier(grads))
        updates, state = tx.update(grads, state, net)
        return optax.apply_updates(net, updates), state, loss

    return step, tx


def bench(task: str, n_seeds: int, steps: int, repeats: int) -> dict:
    """Best model-steps per second of each variant for ``n_seeds`` models of ``task``'s size."""
    obs_dim, act_dim = TASKS[task]
    policy = Policy(obs_dim, act_dim)
    nets = jax.vmap(policy.init_net)(jax.random.split(jax.random.PRNGKey(0), n_seeds))
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(n_seeds, BATCH, obs_dim)), jnp.float32)
    y = jnp.asarray(rng.normal(size=(n_seeds, BATCH, act_dim)), jnp.float32)
    row = {"task": task, "seeds": n_seeds, "steps": steps, "batch": BATCH,
           "params_per_model": int(sum(np.prod(p.shape[1:]) for p in jax.tree.leaves(nets)))}
    fns, args = {}, {}
    for variant in VARIANTS:
        step, tx = _step_fn(policy, variant)

        def run(nets, states, x, y, step=step):
            def body(carry, _):
                n, s = carry
                n, s, loss = jax.vmap(step)(n, s, x, y)
                return (n, s), loss

            return jax.lax.scan(body, (nets, states), None, length=steps)

        args[variant] = (nets, jax.vmap(tx.init)(nets), x, y)
        t0 = time.perf_counter()
        fns[variant] = jax.jit(run).lower(*args[variant]).compile()
        row[f"{variant}_compile_s"] = time.perf_counter() - t0
        jax.block_until_ready(fns[variant](*args[variant]))
    best = dict.fromkeys(VARIANTS, math.inf)
    for _ in range(repeats):
        for variant, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args[variant]))
            best[variant] = min(best[variant], time.perf_counter() - t0)
    for variant in VARIANTS:
        row[f"{variant}_model_steps_per_s"] = n_seeds * steps / best[variant]
    row["per_example_over_batch"] = best["per_example"] / best["batch"]
    return row


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 64, 512])
    p.add_argument("--tasks", nargs="+", choices=sorted(TASKS), default=list(TASKS))
    p.add_argument("--steps", type=int, default=50, help="training steps per timed run")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    args = p.parse_args(argv)
    if min(args.seeds) < 1 or args.steps < 1 or args.repeats < 1:
        p.error("--seeds, --steps and --repeats must be >= 1")
    device = jax.devices()[0]
    print(f"{device.platform} {device.device_kind}, jax {jax.__version__}", flush=True)
    rows = []
    for task in args.tasks:
        for n in args.seeds:
            r = bench(task, n, args.steps, args.repeats)
            rows.append(r)
            print(f"{task:8s} seeds {n:4d}  model-steps/s: batch "
                  f"{r['batch_model_steps_per_s']:9.0f}"
                  f"  per-example {r['per_example_model_steps_per_s']:9.0f}  per-example grads +"
                  f" mean {r['per_example_mean_model_steps_per_s']:9.0f}  (per-example / batch"
                  f" time {r['per_example_over_batch']:.2f}x)", flush=True)
    if args.out:
        meta = {"jax": jax.__version__, "platform": device.platform,
                "device": device.device_kind, "host": platform.processor() or platform.machine(),
                "date": datetime.date.today().isoformat(), "command": " ".join(sys.argv),
                "rows": rows}
        atomic_write_bytes(args.out, json.dumps(meta, indent=2).encode())


if __name__ == "__main__":
    main()
