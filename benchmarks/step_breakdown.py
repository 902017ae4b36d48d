"""Where a model-step's CPU time goes in the paper's 4-optimizer grid, with and without the kernels.

Every case is the 4 x N grid of ``benchmarks/bc_train.py`` (``make_train_many`` over the paper's
four optimizers, one scan, synthetic pairs at qbchain's dimensions, batch 32, state noise), timed
in one process with the cases' runs alternating; the figure is process CPU microseconds per
model-step, which a shared machine's load changes less than wall time. The cases differ in one
piece each, so their differences are the pieces' costs:

* ``xla``: XLA's autodiff and the optax updates (the default);
* ``cpu``: the gradient kernel (``atmom_cpu.make_step``) and the optax updates;
* ``cpu_step``: the step kernel, gradients and updates in one call (``make_step(...,
  update=...)``);
* ``cpu + sgd``: the gradient kernel with four plain SGD rows (optax's ``sgd``, one multiply per
  parameter): ``cpu`` minus this is the four optimizers' update in optax, and ``cpu_step`` minus
  this their update inside the kernel;
* ``cpu + sgd, no noise``: the same without the state noise (``obs_noise=0``): the noise's
  random numbers.

Then, outside the training loop, each optimizer's optax update alone (N models vmapped, fixed
gradients, ``--update-steps`` steps in a scan, minus the same loop without the update).

    python benchmarks/step_breakdown.py --models 50 --steps 500 --repeats 3
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import _checkout  # noqa: F401  (envs/, experiments/ from the checkout)
import jax
import jax.numpy as jnp
import optax
from bc_train import ACT_DIM, OBS_DIM, synthetic_data  # beside this script

import atmom_cpu
from atmom._io import atomic_write_bytes
from atmom.bc.policy import Policy
from atmom.bc.train import TrainConfig, make_train_many, seed_keys
from atmom.optim.optimizers import optimizer_by_name
from experiments.rows import PAPER_ROWS

CASES = ("xla", "cpu", "cpu_step", "cpu + sgd", "cpu + sgd, no noise")


def _configs(case: str, steps: int) -> tuple[list[TrainConfig], list]:
    """The case's four configs and their plug-in steps (None: XLA's)."""
    kernel = {"xla": None, "cpu_step": "cpu_step"}.get(case, "cpu")
    noise = 0.0 if case.endswith("no noise") else 0.03
    rows = [("sgd", {})] * 4 if "sgd" in case else [(r.optimizer, dict(r.kwargs))
                                                       for r in PAPER_ROWS.values()]
    configs = [TrainConfig(optimizer=o, optimizer_kwargs=kw, num_steps=steps, eval_every=steps,
                           log_dof_every=steps // 5, chunk_size=steps, obs_noise=noise)
               for o, kw in rows]
    if kernel is None:
        return configs, [None] * 4
    policy = Policy(OBS_DIM, ACT_DIM)
    return configs, [atmom_cpu.make_step(policy, c.make_optimizer(), update=(
        c.optimizer, c.optimizer_kwargs, c.learning_rate) if kernel == "cpu_step" else None)
        for c in configs]


def _cpu_us(fns, args, repeats: int, model_steps: int) -> list[float]:
    """Best-of-``repeats`` process CPU us per model-step of each jitted fn, runs alternating."""
    compiled = [fn.lower(*args).compile() for fn in fns]
    best = [float("inf")] * len(fns)
    for _ in range(repeats):
        for i, c in enumerate(compiled):
            c0 = time.process_time()
            jax.block_until_ready(c(*args))
            best[i] = min(best[i], (time.process_time() - c0) / model_steps * 1e6)
    return best


def grid(models: int, steps: int, repeats: int) -> dict[str, float]:
    data = synthetic_data(20_000, 2_000)
    keys = seed_keys(range(1, models + 1))
    fns = []
    for case in CASES:
        configs, steps_ = _configs(case, steps)
        fns.append(jax.jit(jax.vmap(make_train_many(configs, data, steps=steps_))))
    return dict(zip(CASES, _cpu_us(fns, (keys,), repeats, 4 * models * steps), strict=True))


def updates(models: int, steps: int, repeats: int) -> dict[str, float]:
    """Each paper optimizer's optax update alone, per model-step, net of the loop around it."""
    policy = Policy(OBS_DIM, ACT_DIM)
    nets = jax.vmap(policy.init_net)(jax.random.split(jax.random.PRNGKey(0), models))
    grads = jax.tree.map(lambda x: 1e-2 * jax.random.normal(jax.random.PRNGKey(1), x.shape), nets)
    scales = jnp.cos(jnp.arange(steps, dtype=jnp.float32))

    def loop(tx):
        def run(nets, state):
            def body(carry, c):
                p, s = carry
                g = jax.tree.map(lambda x: c * x, grads)
                if tx is None:  # the loop alone: the same gradients, a plain step
                    return (jax.tree.map(lambda a, b: a - 1e-3 * b, p, g), s), None
                u, s = jax.vmap(tx.update)(g, s, p)
                return (optax.apply_updates(p, u), s), None
            return jax.lax.scan(body, (nets, state), scales)[0]
        return run

    out = {}
    for key, row in PAPER_ROWS.items():
        tx = optimizer_by_name(row.optimizer)(learning_rate=1e-3, **row.kwargs)
        state = jax.vmap(tx.init)(nets)
        full, base = _cpu_us([jax.jit(loop(tx)), jax.jit(loop(None))], (nets, state), repeats,
                             models * steps)
        out[key] = full - base
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", type=int, default=50, help="models per optimizer")
    p.add_argument("--steps", type=int, default=500, help="training steps per timed run")
    p.add_argument("--update-steps", type=int, default=200)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args = p.parse_args(argv)
    if min(args.models, args.repeats, args.update_steps) < 1 or args.steps < 5 or args.steps % 5:
        p.error("--models, --repeats, --update-steps must be >= 1; --steps a multiple of 5")
    print(f"jax {jax.__version__}, {os.cpu_count()} CPU cores, "
          f"{platform.processor() or platform.machine()}; load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    g = grid(args.models, args.steps, args.repeats)
    for case, us in g.items():
        print(f"grid 4 x {args.models}, {case:>20}: {us:6.1f} us of CPU per model-step", flush=True)
    print(f"  optimizer updates in optax (cpu - cpu + sgd):      {g['cpu'] - g['cpu + sgd']:6.1f}")
    print(f"  optimizer updates in the kernel (cpu_step - sgd):  "
          f"{g['cpu_step'] - g['cpu + sgd']:6.1f}")
    print(f"  state noise (sgd - sgd, no noise):                 "
          f"{g['cpu + sgd'] - g['cpu + sgd, no noise']:6.1f}")
    u = updates(args.models, args.update_steps, args.repeats)
    for key, us in u.items():
        print(f"optax update alone, {key:>14}: {us:6.1f} us of CPU per model-step", flush=True)
    if args.out:
        report = dict(date=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                      jax=jax.__version__, cpu_count=os.cpu_count(), args=vars(args),
                      grid_cpu_us=g, update_cpu_us=u)
        atomic_write_bytes(args.out, json.dumps(report, indent=2).encode())


if __name__ == "__main__":
    main()
