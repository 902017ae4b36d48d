"""Step time of At-Adam and t-Adam against optax.adam, and a BC-shaped training step vs PyTorch.

Runs on whatever JAX backend is present::

    python benchmarks/optimizer_step.py --quick --out results/optimizer_step.json
    python benchmarks/optimizer_step.py                 # full sizes (100M params), for a GPU
    python benchmarks/optimizer_step.py --cases c --out c.json   # only the 1000-leaf case

Cases (``--cases``, default all): (a) the paper's policy MLP (12 -> 5 x [Linear 100, LayerNorm,
ReLU] -> 2 x 4), (b) ``100M * size_scale`` float32 params in 10 leaves, (c) the same in 1000
leaves, (bc) a full behavioural-cloning step (same MLP, batch 32, Gaussian NLL, t-Adam): JAX
jitted vs the authors' PyTorch ``TAdam`` (if ``torch`` and ``tmomentum`` are installed).

Optimizers: ``adam`` (optax), ``t_adam``, ``at_adam`` (atmom, default ``reduction="auto"``: the
per-leaf Mahalanobis sums below 64 leaves, one fused reduction from 64 on) and
``at_adam_per_leaf`` / ``at_adam_fused``: the same At-Adam arithmetic with the reduction of D
forced (``atmom.scale_by_at_adam(reduction=...)``), so that case (c) shows what the fused
reduction buys.

The number that matters is the per-update time inside one jitted ``fori_loop`` of updates (what
a training loop sees; ``*_ms``). Gradients enter the loop as arguments, not as captured
constants, which would be embedded in the program and make a 100M-parameter compile crawl; each
loop's compile time is reported (``*_compile_s``). ``--per-call`` also times one jitted,
state-donating call per update, which includes the host's per-call cost of passing every leaf's
buffers (dominant at 1000 leaves). Achieved bandwidth counts 10 arrays of 4 bytes read or written
per parameter for At-Adam / t-Adam and 7 for Adam. Targets (H100, full size): At-Adam <= 1.45x
Adam in 10 leaves, <= 1.5x in 1000 leaves.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

import atmom
from atmom.optim import tmomentum

OBS, ACT, HIDDEN, DEPTH = 12, 4, 100, 5


def mlp_params(key: jax.Array) -> dict:
    """Parameters of the policy MLP: 5 hidden Linear(100)+LayerNorm, a 2*ACT head."""
    params = {}
    sizes = [OBS] + [HIDDEN] * DEPTH
    keys = jax.random.split(key, DEPTH + 1)
    for i in range(DEPTH):
        params[f"dense{i}"] = {
            "kernel": jax.random.normal(keys[i], (sizes[i], sizes[i + 1])) / np.sqrt(sizes[i]),
            "bias": jnp.zeros(sizes[i + 1]),
        }
        params[f"norm{i}"] = {"scale": jnp.ones(HIDDEN), "bias": jnp.zeros(HIDDEN)}
    params["head"] = {
        "kernel": jax.random.normal(keys[-1], (HIDDEN, 2 * ACT)) / np.sqrt(HIDDEN),
        "bias": jnp.zeros(2 * ACT),
    }
    return params


def mlp_apply(params: dict, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    h = obs
    for i in range(DEPTH):
        h = h @ params[f"dense{i}"]["kernel"] + params[f"dense{i}"]["bias"]
        mu = h.mean(-1, keepdims=True)
        var = h.var(-1, keepdims=True)
        h = (h - mu) * jax.lax.rsqrt(var + 1e-5) * params[f"norm{i}"]["scale"]
        h = jax.nn.relu(h + params[f"norm{i}"]["bias"])
    out = h @ params["head"]["kernel"] + params["head"]["bias"]
    return out[..., :ACT], out[..., ACT:]


def gaussian_nll(params: dict, obs: jax.Array, act: jax.Array) -> jax.Array:
    mean, log_std = mlp_apply(params, obs)
    log_std = jnp.clip(log_std, -5.0, 2.0)
    z = (act - mean) * jnp.exp(-log_std)
    return jnp.mean(jnp.sum(0.5 * z * z + log_std + 0.5 * jnp.log(2 * jnp.pi), -1))


def flat_params(total: int, n_leaves: int) -> dict:
    per = max(1, total // n_leaves)
    return {f"p{i:04d}": jnp.full((per,), 0.01, jnp.float32) for i in range(n_leaves)}


def at_adam_forced(learning_rate: float, reduction: tmomentum.Reduction
                   ) -> optax.GradientTransformation:
    """``atmom.at_adam`` with the reduction of D forced (its default is ``"auto"``)."""
    return optax.chain(atmom.scale_by_at_adam(reduction=reduction),
                       optax.scale_by_learning_rate(learning_rate))


def time_update(tx: optax.GradientTransformation, params: dict, repeats: int) -> float:
    """Fastest seconds of one jitted, state-donating update (gradients held fixed); the minimum
    rather than the median because on a shared machine contention only ever adds time."""
    grads = jax.tree.map(lambda p: jnp.full_like(p, 0.5) + 1e-3 * p, params)
    state = tx.init(params)
    update = jax.jit(lambda g, s, p: tx.update(g, s, p), donate_argnums=(1,))
    for _ in range(3):
        u, state = update(grads, state, params)
    jax.block_until_ready((u, state))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        u, state = update(grads, state, params)
        jax.block_until_ready((u, state))
        times.append(time.perf_counter() - t0)
    return float(np.min(times))


def time_update_in_loop(
    tx: optax.GradientTransformation, params: dict, repeats: int, steps: int = 20
) -> tuple[float, float]:
    """``(fastest seconds per update, compile seconds)`` when ``steps`` updates (and their
    ``apply_updates``) run inside one jitted ``fori_loop``, as in a training loop. Unlike
    :func:`time_update` this excludes the host's per-call cost of passing every leaf's buffers,
    which dominates at 1000 leaves."""
    grads = jax.tree.map(lambda p: jnp.full_like(p, 0.5) + 1e-3 * p, params)

    def loop(p, s, g0):
        def body(i, carry):
            p, s = carry
            # A step-dependent gradient, so that XLA cannot hoist work out of the loop.
            g = jax.tree.map(lambda x: x * (1.0 + 1e-3 * i.astype(x.dtype)), g0)
            u, s = tx.update(g, s, p)
            return optax.apply_updates(p, u), s

        return jax.lax.fori_loop(0, steps, body, (p, s))

    carry = (jax.tree.map(jnp.copy, params), tx.init(params))
    t0 = time.perf_counter()
    run = jax.jit(loop, donate_argnums=(0, 1)).lower(*carry, grads).compile()
    compile_s = time.perf_counter() - t0
    carry = run(*carry, grads)
    jax.block_until_ready(carry)
    times = []
    for _ in range(max(1, repeats // 5)):
        t0 = time.perf_counter()
        carry = run(*carry, grads)
        jax.block_until_ready(carry)
        times.append((time.perf_counter() - t0) / steps)
    return float(np.min(times)), compile_s


OPTIMIZERS = {
    # name: (constructor, float32 arrays read or written per parameter and update)
    "adam": (lambda: optax.adam(1e-3), 7),
    "t_adam": (lambda: atmom.t_adam(1e-3), 10),
    "at_adam": (lambda: atmom.at_adam(1e-3), 10),
    "at_adam_per_leaf": (lambda: at_adam_forced(1e-3, "per_leaf"), 10),
    "at_adam_fused": (lambda: at_adam_forced(1e-3, "fused"), 10),
}


def bench_optimizers(name: str, params: dict, repeats: int, optimizers: list[str],
                     per_call: bool) -> dict:
    """Per-update device time inside a jitted loop (``*_ms``, the number that matters for
    training), its compile time, and with ``per_call`` the time per jitted call including the
    host's dispatch (``*_call_ms``); ratios are against ``adam``."""
    n = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))
    res = {"case": name, "n_params": n, "n_leaves": len(jax.tree.leaves(params))}
    for opt in optimizers:
        make, arrays = OPTIMIZERS[opt]
        sec, compile_s = time_update_in_loop(make(), params, repeats)
        # Progress as each optimizer finishes: a 1000-leaf loop can take minutes to compile.
        print(f"  ... {name} {opt}: {1e3 * sec:.3f} ms/update, compile {compile_s:.1f} s",
              flush=True)
        res[f"{opt}_ms"] = 1e3 * sec
        res[f"{opt}_compile_s"] = compile_s
        res[f"{opt}_GBps"] = arrays * 4 * n / sec / 1e9
        if per_call:
            res[f"{opt}_call_ms"] = 1e3 * time_update(make(), params, repeats)
    if "adam" in optimizers:
        for opt in optimizers:
            if opt != "adam":
                res[f"{opt}_over_adam"] = res[f"{opt}_ms"] / res["adam_ms"]
                if per_call:
                    res[f"{opt}_call_over_adam"] = res[f"{opt}_call_ms"] / res["adam_call_ms"]
    return res


def describe(r: dict, optimizers: list[str]) -> str:
    """One human-readable line per case: per-update ms in the loop, x Adam, GB/s, compile s."""
    parts = [f"{r['case']} n={r['n_params']:,d} leaves={r['n_leaves']}:"]
    for opt in optimizers:
        ratio = f" x{r[f'{opt}_over_adam']:.2f}" if f"{opt}_over_adam" in r else ""
        call = f", per call {r[f'{opt}_call_ms']:.3f} ms" if f"{opt}_call_ms" in r else ""
        parts.append(f"  {opt:17s} {r[f'{opt}_ms']:9.3f} ms/update{ratio:7s} "
                     f"{r[f'{opt}_GBps']:7.1f} GB/s  (compile {r[f'{opt}_compile_s']:.1f} s{call})")
    return "\n".join(parts)


def bench_bc_jax(steps: int, batch: int) -> float:
    params = mlp_params(jax.random.PRNGKey(0))
    tx = atmom.t_adam(1e-3)
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.standard_normal((steps, batch, OBS)), jnp.float32)
    act = jnp.asarray(rng.standard_normal((steps, batch, ACT)), jnp.float32)

    @jax.jit
    def step(p, s, o, a):
        g = jax.grad(gaussian_nll)(p, o, a)
        u, s = tx.update(g, s, p)
        return optax.apply_updates(p, u), s

    state = tx.init(params)
    params, state = step(params, state, obs[0], act[0])
    jax.block_until_ready(params)
    t0 = time.perf_counter()
    for i in range(steps):
        params, state = step(params, state, obs[i], act[i])
    jax.block_until_ready(params)
    return steps / (time.perf_counter() - t0)


def bench_bc_torch(steps: int, batch: int) -> float | None:
    try:  # the [reference] extra
        import torch
        from tmomentum.optimizers import TAdam
    except ImportError:
        return None
    # Intra-op threads only contend with each other on tensors of 100 x 100.
    torch.set_num_threads(1)
    layers: list = []
    width = OBS
    for _ in range(DEPTH):
        layers += [torch.nn.Linear(width, HIDDEN), torch.nn.LayerNorm(HIDDEN), torch.nn.ReLU()]
        width = HIDDEN
    layers.append(torch.nn.Linear(HIDDEN, 2 * ACT))
    net = torch.nn.Sequential(*layers)
    opt = TAdam(net.parameters(), lr=1e-3)
    rng = np.random.default_rng(0)
    obs = torch.from_numpy(rng.standard_normal((steps, batch, OBS)).astype(np.float32))
    act = torch.from_numpy(rng.standard_normal((steps, batch, ACT)).astype(np.float32))

    def one(i):
        out = net(obs[i])
        mean, log_std = out[:, :ACT], out[:, ACT:].clamp(-5.0, 2.0)
        z = (act[i] - mean) * torch.exp(-log_std)
        loss = (0.5 * z * z + log_std + 0.5 * np.log(2 * np.pi)).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    one(0)
    t0 = time.perf_counter()
    for i in range(steps):
        one(i)
    return steps / (time.perf_counter() - t0)


def write_json(path: str, obj: dict) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".json.tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, indent=2)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


CASES = ("a", "b", "c", "bc")


def main() -> None:
    parser = argparse.ArgumentParser(description="t-Adam / At-Adam step time vs optax.adam")
    parser.add_argument("--cases", nargs="+", default=list(CASES), metavar="CASE",
                        help="any of a (policy MLP), b (10 leaves), c (1000 leaves), bc (BC "
                        "step vs PyTorch); default all")
    parser.add_argument("--optimizers", nargs="+", default=list(OPTIMIZERS), metavar="OPT",
                        help=f"any of {', '.join(OPTIMIZERS)}; default all")
    parser.add_argument("--size-scale", type=float, default=None,
                        help="multiply the 100M-parameter cases by this (default 1, or 0.01 with "
                        "--quick)")
    parser.add_argument("--quick", action="store_true", help="CPU sizes: --size-scale 0.01, "
                        "fewer repeats and BC steps")
    parser.add_argument("--repeats", type=int, default=None, help="timed repeats per update")
    parser.add_argument("--per-call", action="store_true",
                        help="also time one jitted call per update (host dispatch included)")
    parser.add_argument("--bc-steps", type=int, default=None, help="timed BC training steps")
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    args = parser.parse_args()
    bad = sorted(set(args.cases) - set(CASES))
    if bad:
        raise SystemExit(f"--cases: unknown {bad}; choose from {list(CASES)}")
    bad = sorted(set(args.optimizers) - set(OPTIMIZERS))
    if bad:
        raise SystemExit(f"--optimizers: unknown {bad}; choose from {list(OPTIMIZERS)}")
    scale = args.size_scale if args.size_scale is not None else (0.01 if args.quick else 1.0)
    if not 0.0 < scale <= 10.0:
        raise SystemExit(f"--size-scale must be in (0, 10], got {scale}")
    repeats = args.repeats or (10 if args.quick else 50)
    bc_steps = args.bc_steps or (200 if args.quick else 1000)
    if repeats < 1 or bc_steps < 1:
        raise SystemExit("--repeats and --bc-steps must be >= 1")
    optimizers = [o for o in OPTIMIZERS if o in args.optimizers]
    total = int(100_000_000 * scale)
    results = {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "backend": jax.default_backend(),
        "device": str(jax.devices()[0].device_kind),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "versions": {"jax": jax.__version__, "optax": optax.__version__},
        "size_scale": scale,
        "repeats": repeats,
        "fused_min_leaves": tmomentum.FUSED_MIN_LEAVES,
        "units": "*_ms: ms per update inside a jitted fori_loop of 20; *_over_adam: ratio to "
                 "adam_ms; *_GBps: achieved bandwidth; *_compile_s: compile seconds of that loop; "
                 "*_call_ms: ms per jitted call incl. host dispatch (--per-call)",
        "cases": [],
    }
    print(f"backend {results['backend']} ({results['device']}), size scale {scale}, "
          f"{repeats} repeats; times per update inside a jitted loop", flush=True)
    makers = {
        "a": ("policy_mlp", lambda: mlp_params(jax.random.PRNGKey(0))),
        "b": ("flat_10_leaves", lambda: flat_params(total, 10)),
        "c": ("flat_1000_leaves", lambda: flat_params(total, 1000)),
    }
    for case in ("a", "b", "c"):
        if case not in args.cases:
            continue
        name, make = makers[case]
        r = bench_optimizers(name, make(), repeats, optimizers, args.per_call)
        results["cases"].append(r)
        print(describe(r, optimizers), flush=True)
    if "bc" in args.cases:
        jax_sps = bench_bc_jax(bc_steps, 32)
        torch_sps = bench_bc_torch(bc_steps, 32)
        results["bc_step"] = {"batch": 32, "steps": bc_steps, "jax_t_adam_steps_per_s": jax_sps,
                              "torch_tadam_steps_per_s": torch_sps}
        torch_txt = ("n/a (torch/tmomentum not installed)" if torch_sps is None
                     else f"{torch_sps:.0f}")
        print(f"BC step (MLP, batch 32, Gaussian NLL, t-Adam): JAX {jax_sps:.0f} steps/s, "
              f"PyTorch TAdam {torch_txt} steps/s")
    if args.out:
        write_json(args.out, results)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
