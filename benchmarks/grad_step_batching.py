"""Cost of the policy's gradient step per model against the number of models in one vmapped op.

The network part of a BC step alone: a fixed batch of 32 (no sampling, no validation), Gaussian
NLL, backward, and a plain SGD update, ``--steps`` times in one ``lax.scan``, for each count of
``--models`` vmapped together. It separates what the number of models per op costs (working set,
op count) from the optimizer and the data pipeline, and compares flax's LayerNorm (autodiff) with
a hand-written LayerNorm+ReLU whose backward pass uses two reductions (``jax.custom_vjp``).
Reported per process CPU second, so that runs on a shared machine compare; the variants' repeats
alternate. Other benchmarks time their own variants here through :func:`bench`.

    python benchmarks/grad_step_batching.py --models 1 10 40 200 --steps 200
"""

from __future__ import annotations

import argparse
import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from atmom._io import atomic_write_bytes
from atmom.bc.policy import Policy, gaussian_nll

OBS_DIM, ACT_DIM, BATCH = 12, 4, 32
_LN_EPS = 1e-6  # flax.linen.LayerNorm's default epsilon


@jax.custom_vjp
def _ln_relu(h, scale, bias):
    return _ln_relu_fwd(h, scale, bias)[0]


def _ln_relu_fwd(h, scale, bias):
    mu = jnp.mean(h, -1, keepdims=True)
    var = jnp.maximum(jnp.mean(h * h, -1, keepdims=True) - mu * mu, 0.0)
    r = jax.lax.rsqrt(var + _LN_EPS)
    xh = (h - mu) * r
    out = xh * scale + bias
    return jnp.maximum(out, 0.0), (xh, r, scale, out > 0)


def _ln_relu_bwd(res, g):
    # d/dh of LayerNorm: r * (g' - mean(g') - xh * mean(g' * xh)), g' = g * scale.
    xh, r, scale, pos = res
    g = jnp.where(pos, g, 0.0)
    gs = g * scale
    dh = r * (gs - jnp.mean(gs, -1, keepdims=True) - xh * jnp.mean(gs * xh, -1, keepdims=True))
    return dh, jnp.sum(g * xh, 0), jnp.sum(g, 0)


_ln_relu.defvjp(_ln_relu_fwd, _ln_relu_bwd)


def _hand_loss(policy: Policy):
    """The policy's NLL on normalised inputs, its LayerNorm+ReLU blocks hand-differentiated."""
    n_hidden = len(policy.hidden_sizes)
    span = policy.log_std_max - policy.log_std_min

    def loss(net, x, y):
        for i in range(n_hidden):
            d, ln = net[f"Dense_{i}"], net[f"LayerNorm_{i}"]
            x = _ln_relu(x @ d["kernel"] + d["bias"], ln["scale"], ln["bias"])
        head = net[f"Dense_{n_hidden}"]
        mean, raw = jnp.split(x @ head["kernel"] + head["bias"], 2, -1)
        log_std = policy.log_std_min + 0.5 * span * (jnp.tanh(raw) + 1.0)
        return jnp.mean(gaussian_nll(mean, log_std, y))

    return loss


def _flax_loss(policy: Policy):
    def loss(net, x, y):
        return jnp.mean(gaussian_nll(*policy.module.apply({"params": net}, x), y))

    return loss


def flax_value_and_grad(policy: Policy):
    """``(net, x, y) -> (loss, grads)`` of one model by ``jax.value_and_grad`` of flax's net."""
    return jax.value_and_grad(_flax_loss(policy))


def hand_value_and_grad(policy: Policy):
    """The same with the hand-differentiated LayerNorm+ReLU blocks."""
    return jax.value_and_grad(_hand_loss(policy))


VARIANTS = {"flax": flax_value_and_grad, "hand_layernorm": hand_value_and_grad}


def bench(n_models: int, steps: int, repeats: int, variants=None) -> dict:
    """Model-steps per CPU second of each variant (``name -> policy -> value_and_grad of one
    model``, vmapped over ``n_models``; default :data:`VARIANTS`) at ``n_models``, the variants'
    repeats interleaved so that a change of load hits all of them alike; best of ``repeats``.
    Also each variant's gradient and loss differences to the first variant's (see below)."""
    variants = VARIANTS if variants is None else variants
    policy = Policy(OBS_DIM, ACT_DIM)
    nets = jax.vmap(policy.init_net)(jax.random.split(jax.random.PRNGKey(0), n_models))
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(n_models, BATCH, OBS_DIM)), jnp.float32)
    y = jnp.asarray(rng.normal(size=(n_models, BATCH, ACT_DIM)), jnp.float32)
    row = {"models": n_models, "steps": steps}
    outs, fns = {}, {}
    for name, make in variants.items():
        vg = jax.vmap(make(policy))
        outs[name] = jax.jit(vg)(nets, x, y)

        def run(nets, x, y, vg=vg):
            def body(n, _):
                _, g = vg(n, x, y)
                return jax.tree.map(lambda p, d: p - 1e-4 * d, n, g), None

            return jax.lax.scan(body, nets, None, length=steps)[0]

        fns[name] = jax.jit(run).lower(nets, x, y).compile()
        jax.block_until_ready(fns[name](nets, x, y))
    best = dict.fromkeys(fns, math.inf)
    for _ in range(repeats):
        for name, fn in fns.items():
            c0 = time.process_time()
            jax.block_until_ready(fn(nets, x, y))
            best[name] = min(best[name], time.process_time() - c0)
    for name in fns:
        row[f"{name}_model_steps_per_cpu_s"] = n_models * steps / best[name]
    (ref_loss, ref_grads), *_ = outs.values()
    for name, (loss, grads) in list(outs.items())[1:]:
        # Per model, the largest difference of each leaf relative to that leaf's largest entry,
        # worst over the leaves: a model whose pre-activation sits within rounding of ReLU's kink
        # has a few gradients that differ by more than rounding, and shows up alone here.
        per_model = np.max([
            np.max(np.abs(a - b).reshape(n_models, -1), 1)
            / (np.max(np.abs(b).reshape(n_models, -1), 1) + 1e-30)
            for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(ref_grads), strict=True)
        ], axis=0)
        row[f"{name}_max_rel_grad_diff"] = float(per_model.max())
        row[f"{name}_median_rel_grad_diff"] = float(np.median(per_model))
        row[f"{name}_models_over_1e-4"] = int(np.sum(per_model > 1e-4))
        row[f"{name}_max_rel_loss_diff"] = float(
            jnp.max(jnp.abs(loss - ref_loss) / jnp.abs(ref_loss)))
    return row


def parse_args(description: str, argv, models: list[int], repeats: int) -> argparse.Namespace:
    """The command line of a :func:`run` benchmark: --models, --steps, --repeats, --out."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--models", type=int, nargs="+", default=models)
    p.add_argument("--steps", type=int, default=200, help="gradient steps per timed run")
    p.add_argument("--repeats", type=int, default=repeats)
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    args = p.parse_args(argv)
    if min(args.models) < 1 or args.steps < 1 or args.repeats < 1:
        p.error("--models, --steps and --repeats must be >= 1")
    return args


def main(argv=None) -> None:
    args = parse_args(__doc__.split("\n")[0], argv, [1, 5, 10, 40, 200], 3)

    def line(n, r):
        return (f"models {n:5d}  flax {r['flax_model_steps_per_cpu_s']:8.0f}  hand LayerNorm "
                f"{r['hand_layernorm_model_steps_per_cpu_s']:8.0f} model-steps per CPU second  "
                f"(grad rel diff median {r['hand_layernorm_median_rel_grad_diff']:.1e}, max "
                f"{r['hand_layernorm_max_rel_grad_diff']:.1e})")

    run(args.models, args.steps, args.repeats, None, line, args.out)


def run(models, steps: int, repeats: int, variants, line, out: str | None) -> list[dict]:
    """:func:`bench` for each model count, printing ``line(n, row)`` after each; the rows also as
    JSON to ``out`` (when given)."""
    rows = []
    for n in models:
        rows.append(bench(n, steps, repeats, variants))
        print(line(n, rows[-1]), flush=True)
    if out:
        atomic_write_bytes(out, json.dumps({"jax": jax.__version__, "rows": rows},
                                           indent=2).encode())
    return rows

if __name__ == "__main__":
    main()
