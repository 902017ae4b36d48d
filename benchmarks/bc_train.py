"""Throughput of BC training in model-steps per second: many seeds in one jit vs PyTorch's loop.

One model-step is one optimizer step of one policy (sample a batch of 32 with replacement, state
noise, forward, Gaussian NLL, backward, optimizer update), plus its share of the periodic
validation. The JAX side times ``jax.jit(jax.vmap(make_train(config, data)))`` over seed keys,
the whole run in one ``lax.scan``; the PyTorch side is the usual Python loop with the authors'
``TAdam`` (``tmomentum`` 1.0.1) on the same 5x100 LayerNorm/ReLU Gaussian MLP and batch.

    python benchmarks/bc_train.py                          # CPU: 1, 10 and 4 x 10 = 40 models
    python benchmarks/bc_train.py --seeds 1000 4000 --grid-seeds 1000 --steps 5000 --no-torch
    python benchmarks/bc_train.py --seeds --grid-seeds 50 --grid-cases scan --steps 500 \
        --eval-every 500 --repeats 1 --torch-steps 500     # CPU: the 4 x 50 grid vs TAdam
    python benchmarks/bc_train.py --seeds --grid-seeds 50 --grid-cases scan --steps 500 \
        --eval-every 500 --repeats 2 --torch-steps 500 --grad-kernel   # ... and with the kernel

Cases:
  * ``seeds``: N models of one optimizer (``--scale-optimizer``, At-Adam lambda=0.999 by default,
    the most work per step) in one vmapped jit, for each N of ``--seeds``;
  * ``grid``: the paper's four optimizers x ``--grid-seeds`` seeds: as four jits run one after
    the other, as one jit holding the four vmapped scans, and as one scan stepping all four
    (``atmom.bc.train.make_train_many``);
  * ``torch``: one model, PyTorch CPU loop with ``TAdam`` (and with ``torch.optim.Adam``).

``--grid-cases`` picks which grid variants run (default the three above); ``passes`` adds the
one-scan grid run over the seeds in passes of ``--pass-seeds`` (``jax.lax.map`` with
``batch_size``). ``--grad-kernel`` adds each case again with the plug-in step
``atmom_cpu.make_step`` (the hand-fused CPU gradient kernel, optax's update; case names end in
", grad kernel") and with its update inside the kernel (``cpu_step``: gradients and optimizer
update in one call; ", step kernel"), their runs alternating with those of the XLA case;
``--grad-kernel cpu_step`` adds only the latter.

Timings exclude compilation (reported separately) and are the best of ``--repeats`` runs.
Targets: >= 20x the PyTorch TAdam figure of the same run for the 4 x >= 50-model grid in one scan
on a CPU (earlier: >= 8x at 4 x 10); >= 1.5e6 model-steps/s on one H100 at 1000+ seeds. On a
shared machine compare ratios of one run, and ``cores`` (CPU seconds per wall second) beside
them: the two sides get different shares of the cores under load.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import tempfile
import time
import types

import _checkout  # noqa: F401  (envs/, experiments/ from the checkout)
import jax
import numpy as np
import scaling  # benchmarks/scaling.py, beside this script

from atmom.bc.train import make_train, make_train_many, seed_keys
from experiments.rows import PAPER_ROWS, train_config

OBS_DIM, ACT_DIM = 12, 4


def synthetic_data(n_train: int, n_val: int, seed: int = 0) -> types.SimpleNamespace:
    """The scaling benchmark's synthetic pairs at the qbchain task's dimensions (12 -> 4)."""
    return scaling.synthetic_data(OBS_DIM, ACT_DIM, n_train, n_val, seed)


def _time(fn, args, repeats: int) -> tuple[float, float, float]:
    """(compile seconds, best run seconds, cores used) of a jitted ``fn``.

    Cores used is process CPU seconds per wall second over the timed runs: below the machine's
    core count when other work shares it, which slows every case, ours and PyTorch's alike.
    """
    return _time_many([fn], args, repeats)[0]


def _time_many(fns, args, repeats: int) -> list[tuple[float, float, float]]:
    """:func:`_time` of several jitted functions of the same arguments, their runs alternating
    (one of each per repeat), so that a change of the machine's load hits all of them alike."""
    compiled, out = [], []
    for fn in fns:
        t0 = time.perf_counter()
        compiled.append(fn.lower(*args).compile())
        out.append([time.perf_counter() - t0, float("inf"), 0.0, 0.0])
    for _ in range(repeats):
        for c, o in zip(compiled, out, strict=True):
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(c(*args))
            dt = time.perf_counter() - t0
            o[1], o[2], o[3] = min(o[1], dt), o[2] + dt, o[3] + time.process_time() - c0
    return [(c, best, cpu / wall) for c, best, wall, cpu in out]


# Case-name suffixes of the runs with atmom_cpu's plug-in step (--grad-kernel).
_SUFFIX = {None: "", "cpu": ", grad kernel", "cpu_step": ", step kernel"}


def _step(cfg, kernel: str | None):
    """The plug-in step of ``kernel`` for ``cfg`` (None: the built-in step)."""
    if kernel is None:
        return None
    import atmom_cpu  # the opt-in plug-in (0.43 s beyond JAX on a 2-core CPU): --grad-kernel

    update = (cfg.optimizer, cfg.optimizer_kwargs, cfg.learning_rate) \
        if kernel == "cpu_step" else None
    return atmom_cpu.make_step(cfg.policy(OBS_DIM, ACT_DIM), cfg.make_optimizer(), update=update)


def _config(name: str, args) -> object:
    cfg = train_config(
        PAPER_ROWS[name],
        num_steps=args.steps,
        eval_every=args.eval_every,
        log_dof_every=args.eval_every // 5,
        chunk_size=args.steps,
        obs_noise=0.03,
    )
    if args.mu_dtype is None:
        return cfg
    # Fewer bytes per step for the memory-bound many-seed case: the first moment in bfloat16.
    kwargs = {**cfg.optimizer_kwargs, "mu_dtype": args.mu_dtype}
    return dataclasses.replace(cfg, optimizer_kwargs=kwargs)


def bench_seeds(args, data) -> list[dict]:
    rows = []
    kernels = [None, *args.grad_kernel]
    cfg = _config(args.scale_optimizer, args)
    trains = [make_train(cfg, data, step=_step(cfg, k)) for k in kernels]
    case = "seeds"
    for n in args.seeds:
        keys = seed_keys(range(1, n + 1))
        fns = [jax.jit(jax.vmap(train)) for train in trains]
        for fn, k, (compile_s, run_s, cores) in zip(
                fns, kernels, _time_many(fns, (keys,), args.repeats), strict=True):
            if args.profile:
                # One more run under the profiler (perfetto trace), to see where a step's time
                # goes.
                with jax.profiler.trace(os.path.join(args.profile, f"seeds{n}{k or ''}"),
                                        create_perfetto_trace=True):
                    jax.block_until_ready(fn(keys))
            rows.append(
                dict(
                    case=case + _SUFFIX[k],
                    optimizer=args.scale_optimizer,
                    models=n,
                    steps=args.steps,
                    compile_s=compile_s,
                    run_s=run_s,
                    cores_used=cores,
                    model_steps_per_s=n * args.steps / run_s,
                )
            )
            _print(rows[-1])
    return rows


def bench_grid(args, data) -> list[dict]:
    n = args.grid_seeds
    keys = seed_keys(range(1, n + 1))
    kernels = [None, *args.grad_kernel]
    configs = [_config(name, args) for name in PAPER_ROWS]
    steps = {k: [_step(c, k) for c in configs] for k in kernels}
    trains = {k: [jax.vmap(make_train(c, data, step=s)) for c, s in zip(configs, steps[k],
                                                                        strict=True)]
              for k in kernels}
    total_models = n * len(PAPER_ROWS)
    rows = []
    base = dict(optimizer="+".join(PAPER_ROWS), models=total_models, steps=args.steps)
    if "jits" in args.grid_cases:
        # Per optimizer, its XLA and kernel programs alternate their runs (with --grad-kernel).
        timed = [_time_many([jax.jit(trains[k][i]) for k in kernels], (keys,), args.repeats)
                 for i in range(len(PAPER_ROWS))]
        for j, k in enumerate(kernels):
            compile_s = sum(t[j][0] for t in timed)
            run_s = sum(t[j][1] for t in timed)
            rows.append(dict(base, case="grid: 4 jits" + _SUFFIX[k],
                             compile_s=compile_s, run_s=run_s,
                             cores_used=float(np.mean([t[j][2] for t in timed])),
                             model_steps_per_s=total_models * args.steps / run_s))
            _print(rows[-1])
    many = {k: make_train_many(configs, data, steps=steps[k]) for k in kernels}
    cases = [
        # Four scans in one program, run one after the other ...
        ("jit", "grid: 1 jit", lambda k: jax.jit(lambda key: tuple(t(key) for t in trains[k]))),
        # ... and one scan whose body steps all four optimizers' models side by side ...
        ("scan", "grid: 1 scan", lambda k: jax.jit(jax.vmap(many[k]))),
    ] + [
        # ... and that scan over the seeds in passes of c (lax.map's batching): a smaller working
        # set per pass, in case the caches, not the op count, bound the CPU (they did not;
        # docs/benchmarks.md).
        ("passes", f"grid: 1 scan, passes of {c} seeds",
         lambda k, c=c: jax.jit(lambda key: jax.lax.map(many[k], key, batch_size=c)))
        for c in args.pass_seeds
    ]
    for name, case, build in cases:
        if name not in args.grid_cases:
            continue
        # With --grad-kernel, the XLA and the kernel program of a case alternate their runs.
        timed = _time_many([build(k) for k in kernels], (keys,), args.repeats)
        for k, (compile_s, run_s, cores) in zip(kernels, timed, strict=True):
            rows.append(dict(base, case=case + _SUFFIX[k], compile_s=compile_s,
                             run_s=run_s, cores_used=cores,
                             model_steps_per_s=total_models * args.steps / run_s))
            _print(rows[-1])
    return rows


def bench_torch(args, data) -> list[dict]:
    try:  # the [reference] extra
        import torch
        from tmomentum.optimizers import TAdam
    except ImportError as e:
        print(f"torch case skipped: {e}")
        return []

    class GaussianMLP(torch.nn.Module):
        def __init__(self):
            super().__init__()
            layers, width = [], OBS_DIM
            for _ in range(5):
                layers += [torch.nn.Linear(width, 100), torch.nn.LayerNorm(100), torch.nn.ReLU()]
                width = 100
            self.body = torch.nn.Sequential(*layers)
            self.head = torch.nn.Linear(100, 2 * ACT_DIM)

        def forward(self, x):
            mean, raw = self.head(self.body(x)).chunk(2, dim=-1)
            return mean, -5.0 + 3.5 * (torch.tanh(raw) + 1.0)

    # Matrices of 32x100 gain nothing from intra-op threads; extra threads only contend.
    torch.set_num_threads(args.torch_threads)
    device = torch.device(args.torch_device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("torch case skipped: --torch-device cuda but torch sees no CUDA device")
        return []
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    obs = torch.from_numpy(data.obs).to(device)
    actions = torch.from_numpy(data.actions).to(device)
    mu, sd = obs.mean(0), obs.std(0)
    rows = []
    for label, make_opt in (
        ("torch TAdam", lambda p: TAdam(p, lr=1e-3, k_dof=1.0)),
        ("torch Adam", lambda p: torch.optim.Adam(p, lr=1e-3)),
    ):
        torch.manual_seed(0)
        model = GaussianMLP().to(device)
        opt = make_opt(model.parameters())

        def step(model=model, opt=opt):
            idx = torch.randint(0, obs.shape[0], (32,), device=device)
            x = obs[idx] + 0.03 * torch.randn(32, OBS_DIM, device=device)
            mean, log_std = model((x - mu) / sd)
            z = (actions[idx] - mean) * torch.exp(-log_std)
            loss = (0.5 * z * z + log_std).sum(-1).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        for _ in range(50):
            step()
        sync()
        best, wall, cpu = float("inf"), 0.0, 0.0
        for _ in range(args.repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(args.torch_steps):
                step()
            sync()
            dt = time.perf_counter() - t0
            best, wall, cpu = min(best, dt), wall + dt, cpu + time.process_time() - c0
        rows.append(
            dict(
                case=label,
                optimizer=label.split()[1],
                models=1,
                steps=args.torch_steps,
                compile_s=0.0,
                run_s=best,
                cores_used=cpu / wall,
                model_steps_per_s=args.torch_steps / best,
                torch_threads=torch.get_num_threads(),
                torch_device=str(device),
            )
        )
        _print(rows[-1])
    return rows


def _print(row: dict) -> None:
    print(
        f"{row['case']:>14}  {row['optimizer']:>36}  models {row['models']:>5}  "
        f"steps {row['steps']:>6}  compile {row['compile_s']:7.1f}s  run {row['run_s']:8.2f}s  "
        f"cores {row['cores_used']:4.2f}  "
        f"{row['model_steps_per_s']:12,.0f} model-steps/s",
        flush=True,
    )


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, nargs="*", default=[1, 10],
                   help="model counts for the one-optimizer scaling case")
    p.add_argument("--grid-seeds", type=int, default=10,
                   help="seeds per optimizer in the 4-optimizer grid (0 skips it)")
    p.add_argument("--grid-cases", nargs="+", choices=["jits", "jit", "scan", "passes"],
                   default=["jits", "jit", "scan"],
                   help="which ways of running the grid to time (default: the first three)")
    p.add_argument("--pass-seeds", type=int, nargs="+", default=[10], metavar="C",
                   help="the 'passes' case: seeds per pass of the one-scan grid")
    p.add_argument("--scale-optimizer", default="at_adam_0.999", choices=list(PAPER_ROWS))
    p.add_argument("--steps", type=int, default=2000, help="training steps per timed run")
    p.add_argument("--eval-every", type=int, default=500)
    p.add_argument("--train-size", type=int, default=20_000)
    p.add_argument("--val-size", type=int, default=2_000)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--torch-steps", type=int, default=1000)
    p.add_argument("--torch-threads", type=int, default=1)
    p.add_argument("--torch-device", choices=("cpu", "cuda"), default="cpu",
                   help="where the PyTorch reference runs (cuda: the GPU peer, one model)")
    p.add_argument("--no-torch", action="store_true", help="skip the PyTorch reference")
    p.add_argument("--matmul-precision", choices=["default", "high", "highest"], default=None,
                   help="jax_default_matmul_precision (GPU: 'default' allows TF32)")
    p.add_argument("--mu-dtype", choices=["bfloat16", "float32"], default=None,
                   help="dtype of the first moment (default: that of the params, float32)")
    p.add_argument("--grad-kernel", nargs="*", choices=("cpu", "cpu_step"), default=None,
                   metavar="KERNEL",
                   help="also time each case with atmom_cpu's plug-in step: 'cpu' (the "
                        "hand-fused CPU gradient kernel) and/or 'cpu_step' (gradients and "
                        "optimizer update in one call); the bare flag times both. Their runs "
                        "alternate with the XLA case's")
    p.add_argument("--profile", default=None, metavar="DIR",
                   help="also trace one run of each seeds case into DIR (perfetto JSON)")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args = p.parse_args(argv)
    if args.grad_kernel is None:
        args.grad_kernel = []
    elif not args.grad_kernel:
        args.grad_kernel = ["cpu", "cpu_step"]
    args.grad_kernel = list(dict.fromkeys(args.grad_kernel))
    if any(n < 1 for n in args.seeds) or args.grid_seeds < 0:
        p.error("--seeds must be >= 1 and --grid-seeds >= 0")
    if any(c < 1 for c in args.pass_seeds):
        p.error("--pass-seeds must be >= 1")
    if args.steps < 1 or args.steps % args.eval_every or args.eval_every % 5:
        p.error("--steps must be a positive multiple of --eval-every, itself a multiple of 5")
    counts = (args.repeats, args.torch_steps, args.torch_threads, args.train_size, args.val_size)
    if min(counts) < 1:
        p.error("--repeats, --torch-steps, --torch-threads, --train-size, --val-size must be >= 1")
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.matmul_precision is not None:
        jax.config.update("jax_default_matmul_precision", args.matmul_precision)
    device = jax.devices()[0]
    print(f"jax {jax.__version__} on {device.platform} ({device.device_kind}), "
          f"{os.cpu_count()} CPU cores, {platform.processor() or platform.machine()}")
    data = synthetic_data(args.train_size, args.val_size)
    rows = bench_seeds(args, data)
    if args.grid_seeds:
        rows += bench_grid(args, data)
    if not args.no_torch:
        rows += bench_torch(args, data)
    torch_tadam = next((r for r in rows if r["case"] == "torch TAdam"), None)
    if torch_tadam is not None:
        for r in rows:
            r["vs_torch_tadam"] = r["model_steps_per_s"] / torch_tadam["model_steps_per_s"]
            if r["case"].startswith("grid"):
                per_cpu = (r["vs_torch_tadam"] * torch_tadam["cores_used"]
                           / max(r["cores_used"], 1e-9))
                print(f"{r['case']}: {r['vs_torch_tadam']:.1f}x PyTorch TAdam "
                      f"({per_cpu:.1f}x per CPU second; target >= 20x at 4 x >= 50 models)")
    if args.out:
        report = dict(
            date=datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            jax=jax.__version__,
            backend=device.platform,
            device=device.device_kind,
            cpu_count=os.cpu_count(),
            args=vars(args),
            rows=rows,
        )
        folder = os.path.dirname(os.path.abspath(args.out))
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".bc_train.", suffix=".json")
        with os.fdopen(fd, "w") as f:
            json.dump(report, f, indent=2)
        os.replace(tmp, args.out)


if __name__ == "__main__":
    main()
