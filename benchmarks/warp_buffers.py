"""How much of MuJoCo Warp's contact pool and constraint rows whole episodes use.

    python benchmarks/warp_buffers.py --task qbchain --batch 256 --operator random,expert,amateur

Under ``impl="warp"`` a vmapped batch shares one pool of ``naconmax`` contacts, and each env has
``njmax`` constraint rows; what does not fit is dropped (docs/envs.md). This rolls out ``--batch``
whole episodes (the task's budget) per operator with generous buffers (``--contacts-per-env`` per
env, ``--njmax`` rows) and reports, over all steps, the peak of the pool's mean contacts per env
(what ``naconmax / batch`` must cover), the most contacts of one env, the most rows of one env
(what ``njmax`` must cover), and whether anything overflowed during the measurement itself.

Operators: ``random`` (uniform actions in the ctrl range, as ``benchmarks/env_step.py``),
``expert`` (the task's scripted expert) and ``amateur`` (the amateur operator around it at
``--skill``).
"""

from __future__ import annotations

import argparse
import json
import time

import _checkout  # noqa: F401  (envs/, experiments/ from the checkout)
import jax
import numpy as np

import envs
from atmom._io import atomic_write_bytes
from atmom.cli import positive_int
from envs.demos import make_expert
from envs.mjx_env import warp_overflows, warp_usage
from envs.operators.amateur import Amateur, AmateurConfig

OPERATORS = ("random", "expert", "amateur")


def _operator(name: str, task: str, env, skill: float):
    """(init(key, state), act(op_state, state, key) -> (action, op_state)) of one env."""
    if name == "random":
        lo, hi = env.ctrl_range
        return (lambda k, s: ()), (lambda o, s, k: (jax.random.uniform(k, lo.shape, minval=lo,
                                                                       maxval=hi), o))
    op = make_expert(task, env)
    if name == "amateur":
        op = Amateur(op, AmateurConfig(skill=skill))
    return op.init, (lambda o, s, k: op.act(o, s, k)[:2])


def measure(task: str, operator: str, batch: int, contacts_per_env: int, njmax: int | None,
            skill: float = 1.0, seed: int = 0) -> dict:
    """Peak buffer use over ``batch`` whole episodes of ``operator`` on ``task`` under Warp."""
    env = envs.make(task, impl="warp", naconmax=contacts_per_env * batch, njmax=njmax)
    init, act = _operator(operator, task, env, skill)
    budget = env.config.episode_length

    def run(key):
        k_reset, k_op, k_run = jax.random.split(key, 3)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, batch))
        op_state = jax.vmap(init)(jax.random.split(k_op, batch), state)

        def body(carry, k):
            state, op_state = carry
            action, op_state = jax.vmap(act)(op_state, state, jax.random.split(k, batch))
            state = jax.vmap(env.step)(state, action)
            return (state, op_state), (warp_usage(state.pipeline_state),
                                       state.metrics["success"])

        (state, _), (usage, success) = jax.lax.scan(body, (state, op_state),
                                                    jax.random.split(k_run, budget))
        # Warp only ORs into the overflow flags after reset, so the last step's carry them all.
        return state.pipeline_state, usage, success

    t0 = time.perf_counter()
    data, usage, success = jax.jit(run)(jax.random.PRNGKey(seed))
    usage = {k: np.asarray(v) for k, v in usage.items()}
    return {
        "task": envs.ALIASES.get(task, task), "operator": operator, "batch": batch,
        "steps": budget, "contacts_per_env": contacts_per_env,
        "njmax": env.njmax,
        "peak_mean_contacts_per_env": float(usage["contacts"].max() / batch),
        "max_contacts_one_env": int(usage["contacts_max_env"].max()),
        "max_rows_one_env": int(usage["rows_max_env"].max()),
        "final_success": float(np.asarray(success)[-1].mean()),
        "overflow": warp_overflows(data), "seconds": time.perf_counter() - t0,
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="qbchain",
                   choices=sorted({*envs.ALIASES, *envs.ALIASES.values()}))
    p.add_argument("--operator", default="random,expert,amateur",
                   help=f"comma-separated, of {', '.join(OPERATORS)}")
    p.add_argument("--batch", type=positive_int, default=256)
    p.add_argument("--contacts-per-env", type=positive_int, default=32,
                   help="pool per env during the measurement (generous, so nothing drops)")
    p.add_argument("--njmax", type=positive_int, default=None,
                   help="rows per env during the measurement (default: the env's)")
    p.add_argument("--skill", type=float, default=1.0, help="amateur severity in [0, 1]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="also write the results here")
    args = p.parse_args(argv)
    ops = [o.strip() for o in args.operator.split(",") if o.strip()]
    bad = [o for o in ops if o not in OPERATORS]
    if bad or not ops:
        p.error(f"--operator: unknown {', '.join(bad) or '(none given)'}; "
                f"choose from {', '.join(OPERATORS)}")
    if not 0.0 <= args.skill <= 1.0:
        p.error(f"--skill must be in [0, 1], got {args.skill}")

    rows = []
    print("| operator | peak mean contacts/env | most contacts, one env | most rows, one env "
          "| final success | overflow during measurement |")
    print("|---|---:|---:|---:|---:|---|")
    for op in ops:
        r = measure(args.task, op, args.batch, args.contacts_per_env, args.njmax, args.skill,
                    args.seed)
        rows.append(r)
        print(f"| {op} | {r['peak_mean_contacts_per_env']:.2f} | {r['max_contacts_one_env']} | "
              f"{r['max_rows_one_env']} | {r['final_success']:.2f} | {r['overflow'] or 'none'} |",
              flush=True)
    if args.json:
        atomic_write_bytes(args.json, json.dumps(rows, indent=1).encode())


if __name__ == "__main__":
    main()
