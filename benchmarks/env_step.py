"""Env steps per second: jit + vmap of ``env.step`` under ``lax.scan``, beside MuJoCo C.

    python benchmarks/env_step.py --task all --batch 1,256,4096 --steps 20

For each task and batch size: compile time, then the best of ``--repeats`` timed runs of a scan of
``--steps`` control steps with uniform random actions in the ctrl range. One env step is
``n_substeps`` physics steps, so both rates are printed. MuJoCo C runs the same model through
``mujoco.rollout`` with one thread per core and the same number of physics steps per trajectory
(``--c-batch`` trajectories, default: the largest batch).

Each batch runs in a child process with a time limit (``--timeout``), so a size that stalls (see
docs/benchmarks.md, "Env step") is reported and the others still run.

On a multi-core CPU, XLA's parallel thunk runtime can park for good (no CPU use) once a vmapped
``mjx.step`` batch of the qbchain model reaches 1024. Two workarounds, both measured there:
``--chunk 512`` steps the batch as a ``lax.map`` over chunks of 512 envs inside the same jit, and
``--jax-cpus 1`` pins the JAX child to one core, so XLA runs single-threaded; and
``--xla-flags=--xla_cpu_enable_concurrency_optimized_scheduler=false`` keeps one batch on all cores.

``--impl warp`` steps the same envs with MuJoCo Warp (``envs.make(task, impl="warp")``; needs
``warp-lang``), with a contact pool of ``--contacts-per-env`` times the envs of one vmapped step and
``--njmax`` constraint rows per env; a run in which any env dropped contacts or rows (Warp's
overflow flags) is marked ``OVERFLOW``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import sys
import time

import _checkout  # noqa: F401  (envs/, experiments/ from the checkout)
import numpy as np


def _load(task: str, impl: str = "jax", n_envs: int = 1, contacts_per_env: int = 16,
          njmax: int | None = None):
    """The task's env; under Warp with a contact pool for ``n_envs`` envs stepped in one vmap."""
    import envs  # 7.9 s with JAX on a 2-core CPU: each spawned child imports this module

    if impl == "jax":
        return envs.make(task)
    return envs.make(task, impl=impl, naconmax=contacts_per_env * n_envs, njmax=njmax)


def _jax_worker(task: str, batch: int, steps: int, repeats: int, queue, xla_flags: str,
                chunk: int = 0, cpus: int = 0, impl: str = "jax",
                contacts_per_env: int = 16, njmax: int | None = None) -> None:
    # Both before jax is imported in this fresh (spawned) process: XLA sizes its thread pool from
    # the CPUs this process may run on, and reads XLA_FLAGS once.
    if cpus:
        os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[:cpus])
    if xla_flags:
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {xla_flags}".strip()
    # JAX (and atmom, envs below) only now, after this child's affinity and XLA_FLAGS.
    import jax
    import jax.numpy as jnp

    env = _load(task, impl, batch, contacts_per_env, njmax)  # --chunk is for impl jax only
    lo = jnp.asarray(env.mj_model.actuator_ctrlrange[:, 0], jnp.float32)
    hi = jnp.asarray(env.mj_model.actuator_ctrlrange[:, 1], jnp.float32)
    from atmom.bc.evaluate import map_in_groups
    from envs.mjx_env import warp_overflows

    def step(s, a):
        if not 0 < chunk < batch:
            return jax.vmap(env.step)(s, a)
        # One XLA program still, but each vmapped step sees at most `chunk` envs (module doc).
        return map_in_groups(lambda sa: jax.vmap(env.step)(*sa), (s, a), chunk)

    def run(state, key):
        def body(s, k):
            a = jax.random.uniform(k, (batch, env.action_size), minval=lo, maxval=hi)
            return step(s, a), ()
        state, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state

    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    queue.put({"stage": "reset"})
    state = jax.block_until_ready(jax.jit(jax.vmap(env.reset))(keys))
    fn = jax.jit(run)
    queue.put({"stage": "compile"})
    t0 = time.perf_counter()
    compiled = fn.lower(state, jax.random.PRNGKey(1)).compile()
    compile_s = time.perf_counter() - t0
    queue.put({"stage": "run"})
    best = float("inf")
    for r in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(state, jax.random.PRNGKey(2 + r)))
        best = min(best, time.perf_counter() - t0)
    finite = bool(jnp.all(jnp.isfinite(out.obs)))
    n_sub = getattr(getattr(env, "config", None), "n_substeps", 1)
    queue.put({"batch": batch, "compile_s": compile_s, "run_s": best,
               "env_steps_per_s": batch * steps / best,
               "physics_steps_per_s": batch * steps * n_sub / best, "finite": finite,
               "backend": jax.default_backend(), "chunk": chunk if 0 < chunk < batch else batch,
               "cpus": len(os.sched_getaffinity(0)), "impl": impl,
               "overflow": warp_overflows(out.pipeline_state) if impl == "warp" else ""})


def _proc_usage(pid: int) -> tuple[float, float]:
    """(cpu seconds, resident GiB) of process ``pid`` from /proc; (nan, nan) where unavailable."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        with open(f"/proc/{pid}/statm") as f:
            rss_pages = int(f.read().split()[1])
    except (OSError, IndexError, ValueError):
        return float("nan"), float("nan")
    cpu = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime
    return cpu, rss_pages * os.sysconf("SC_PAGE_SIZE") / 2**30


def bench_jax(task: str, batch: int, steps: int, repeats: int, timeout: float,
              xla_flags: str = "", chunk: int = 0, cpus: int = 0, impl: str = "jax",
              contacts_per_env: int = 16, njmax: int | None = None) -> dict:
    """Run one batch size in a child; on a timeout, say which stage hung and how busy it was."""
    if chunk and batch > chunk and batch % chunk:
        raise ValueError(f"batch {batch} is not a multiple of --chunk {chunk}")
    ctx = mp.get_context("spawn")  # a fresh XLA runtime per size: compile caches don't leak
    queue = ctx.Queue()
    proc = ctx.Process(target=_jax_worker,
                       args=(task, batch, steps, repeats, queue, xla_flags, chunk, cpus, impl,
                             contacts_per_env, njmax))
    proc.start()
    stage, t_start, peak_rss, samples = "setup", time.perf_counter(), 0.0, []
    result = None
    while time.perf_counter() - t_start < timeout:
        try:
            msg = queue.get(timeout=1.0)
        except Exception:  # queue.Empty, raised under its own module
            msg = None
        if msg is not None:
            if "stage" in msg:
                stage = msg["stage"]
                continue
            result = msg
            break
        if not proc.is_alive():
            break
        cpu, rss = _proc_usage(proc.pid)
        peak_rss = max(peak_rss, rss) if rss == rss else peak_rss
        samples.append((time.perf_counter() - t_start, cpu))
    proc.join(5.0)
    if proc.is_alive():
        proc.kill()
        proc.join()
    if result is not None:
        result["peak_rss_gib"] = round(peak_rss, 2)
        return result
    # CPU use over the last 30 s tells a busy compile from a process that waits on something.
    recent = [s for s in samples if s[0] >= samples[-1][0] - 30] if samples else []
    busy = ((recent[-1][1] - recent[0][1]) / max(recent[-1][0] - recent[0][0], 1e-9)
            if len(recent) > 1 else float("nan"))
    why = "timed out" if proc.exitcode in (None, -9) else f"worker exited with code {proc.exitcode}"
    return {"batch": batch, "error": f"{why} after {time.perf_counter() - t_start:.0f} s in stage "
            f"{stage!r}; last 30 s used {busy:.2f} cores; peak RSS {peak_rss:.2f} GiB"}


def bench_mujoco_c(task: str, batch: int, steps: int, nthread: int, repeats: int = 1) -> dict:
    # Not at the top: each spawned child imports this module (JAX and envs: 7.9 s on a 2-core CPU).
    import jax
    import mujoco
    from mujoco import rollout

    env = _load(task)
    m = env.mj_model
    n_sub = getattr(getattr(env, "config", None), "n_substeps", 1)
    # Start from the env's own reset states, so contacts and poses match the JAX runs.
    states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), batch))
    qpos = np.asarray(states.pipeline_state.qpos, np.float64)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    d = mujoco.MjData(m)
    init = np.empty((batch, mujoco.mj_stateSize(m, spec)))
    for i in range(batch):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = qpos[i]
        mujoco.mj_forward(m, d)
        mujoco.mj_getState(m, d, init[i], spec)
    rng = np.random.default_rng(0)
    lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    ctrl = rng.uniform(lo, hi, size=(batch, steps, m.nu))
    ctrl = np.repeat(ctrl, n_sub, axis=1)  # hold each action for n_substeps, like env.step
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    rollout.rollout(m, datas, init[:1], ctrl[:1, :2])  # warm-up
    run_s = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, _ = rollout.rollout(m, datas, init, ctrl)
        run_s = min(run_s, time.perf_counter() - t0)
    return {"batch": batch, "nthread": nthread, "run_s": run_s,
            "env_steps_per_s": batch * steps / run_s,
            "physics_steps_per_s": batch * steps * n_sub / run_s,
            "finite": bool(np.all(np.isfinite(state)))}


def _fmt(r: dict) -> str:
    if "error" in r:
        return f"  batch {r['batch']:>6}: {r['error']}"
    extra = f"compile {r['compile_s']:6.1f} s  " if "compile_s" in r else ""
    if r.get("chunk", r["batch"]) != r["batch"]:
        extra += f"chunks of {r['chunk']}  "
    if "peak_rss_gib" in r:
        extra += f"rss {r['peak_rss_gib']:5.2f} GiB  "
    return (f"  batch {r['batch']:>6}: {extra}run {r['run_s']:7.3f} s  "
            f"{r['env_steps_per_s']:>12,.0f} env steps/s  "
            f"{r['physics_steps_per_s']:>12,.0f} physics steps/s  finite={r['finite']}"
            + (f"  OVERFLOW {r['overflow']}" if r.get("overflow") else ""))


def _positive_ints(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated ints, got {text!r}") from None
    if not values or any(v <= 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive ints, got {text!r}")
    return values


def main(argv=None) -> None:
    # The task registry (its names are the --task choices); jax loads with it. Not at the top:
    # each spawned child imports this module (JAX and envs: 7.9 s on a 2-core CPU).
    import envs

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="all", choices=[*envs.REGISTRY, *envs.ALIASES, "all"])
    parser.add_argument("--batch", type=_positive_ints, default=[1, 256, 4096])
    parser.add_argument("--steps", type=int, default=20, help="control steps per timed run")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--timeout", type=float, default=900.0, help="s per batch size")
    parser.add_argument("--c-batch", type=int, default=None)
    parser.add_argument("--nthread", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--no-c", action="store_true", help="skip the MuJoCo C comparison")
    parser.add_argument("--json", default=None, help="also write the results here")
    parser.add_argument("--xla-flags", default="",
                        help="extra XLA_FLAGS for the JAX runs, e.g. "
                        "--xla_cpu_enable_concurrency_optimized_scheduler=false "
                        "(see docs/benchmarks.md)")
    parser.add_argument("--chunk", type=int, default=0,
                        help="step batches larger than this as a lax.map over chunks of this "
                        "many envs (0: off); 512 avoids the CPU stall at batch >= 1024")
    parser.add_argument("--jax-cpus", type=int, default=0,
                        help="pin the JAX child to this many cores (0: all); 1 also avoids the "
                        "CPU stall")
    parser.add_argument("--impl", default="jax", choices=["jax", "warp"],
                        help="MJX implementation of the JAX runs (warp: MuJoCo Warp)")
    parser.add_argument("--contacts-per-env", type=int, default=16,
                        help="with --impl warp: contact pool per env of one vmapped step")
    parser.add_argument("--njmax", type=int, default=None,
                        help="with --impl warp: constraint rows per env (default: the env's)")
    args = parser.parse_args(argv)
    if args.contacts_per_env <= 0:
        parser.error("--contacts-per-env must be positive")
    if args.njmax is not None and (args.impl != "warp" or args.njmax <= 0):
        parser.error("--njmax takes a positive int and needs --impl warp")
    if args.impl == "warp" and args.chunk:
        # Warp's contact pool is shared by the envs of one vmap, so it cannot be split in chunks.
        parser.error("--chunk works with --impl jax only")
    if args.steps <= 0 or args.repeats <= 0 or args.timeout <= 0 or args.nthread <= 0:
        parser.error("--steps, --repeats, --timeout and --nthread must be positive")
    if args.chunk < 0 or args.jax_cpus < 0:
        parser.error("--chunk and --jax-cpus must be >= 0")
    if args.jax_cpus > len(os.sched_getaffinity(0)):
        parser.error(f"--jax-cpus {args.jax_cpus} exceeds the {len(os.sched_getaffinity(0))} "
                     "cores this process may use")
    bad = [b for b in args.batch if args.chunk and b > args.chunk and b % args.chunk]
    if bad:
        parser.error(f"--batch sizes {bad} are not multiples of --chunk {args.chunk}")

    tasks = tuple(envs.REGISTRY) if args.task == "all" else (envs.task_name(args.task),)
    load = os.getloadavg()
    print(f"machine: {platform.node()} {platform.machine()} {os.cpu_count()} cpus, "
          f"python {platform.python_version()}, load average {load[0]:.1f} (1 min)")
    results = {}
    for task in tasks:
        try:
            envs.task_class(task)
        except ImportError as err:
            print(f"{task}: skipped ({err})")
            continue
        print(f"{task}: MJX impl={args.impl} (jit + vmap + scan of {args.steps} steps)")
        rows = []
        for b in args.batch:
            rows.append(bench_jax(task, b, args.steps, args.repeats, args.timeout,
                                  args.xla_flags, args.chunk, args.jax_cpus, args.impl,
                                  args.contacts_per_env, args.njmax))
            print(_fmt(rows[-1]), flush=True)
        row_c = None
        if not args.no_c:
            cb = args.c_batch or max(args.batch)
            print(f"{task}: MuJoCo C (mujoco.rollout, {args.nthread} threads)")
            row_c = bench_mujoco_c(task, cb, args.steps, args.nthread, args.repeats)
            print(_fmt(row_c), flush=True)
        results[task] = {"jax": rows, "mujoco_c": row_c, "xla_flags": args.xla_flags,
                         "chunk": args.chunk, "jax_cpus": args.jax_cpus, "impl": args.impl,
                         "contacts_per_env": args.contacts_per_env, "njmax": args.njmax}
    if args.json:
        tmp = f"{args.json}.tmp{os.getpid()}"
        with open(tmp, "w") as f:
            json.dump({"argv": sys.argv[1:], "load_average": load, "results": results}, f,
                      indent=2)
        os.replace(tmp, args.json)


if __name__ == "__main__":
    main()
