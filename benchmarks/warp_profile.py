"""Where MuJoCo Warp's physics step spends its time on a task's model (CUDA GPU).

    python benchmarks/warp_profile.py --task qbchain --nworld 262144 --njmax 100

Runs the MuJoCo Warp that MJX itself uses (``mujoco.mjx.third_party.mujoco_warp``) directly, with
no JAX around the step, on ``--nworld`` copies of the task's model started from the env's own
reset states (``--reset-batch`` of them, tiled), with new uniform random controls every control
step (as ``benchmarks/env_step.py``). It reports:

- the native rate: a CUDA graph of ``--steps`` control steps (``n_substeps`` physics steps each),
  best of ``--repeats`` launches, in physics and env steps/s, to set beside the MJX path's
  ``env_step.py --impl warp`` at the same batch and buffers;
- the event trace of ``--trace-steps`` control steps (MuJoCo Warp's ``event_scope`` timers, one
  pair of CUDA events around each of its stages): milliseconds per physics step of every stage,
  nested, with its share of the step. It runs outside a CUDA graph, which inflates the absolute
  times (3-4x for qbchain on an H100), most for stages of many small launches: its shares say
  where to look, and the graph's rate whether a change helped.

On a CPU (Warp's CPU backend) only the rate is measured, from plain launches.

``--override "opt.broadphase_filter = plane | sphere | aabb | obb"`` (repeatable) changes
MuJoCo Warp's model options in MuJoCo Warp's own notation, to try settings before putting them in
an XML or a config.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import _checkout  # noqa: F401  (envs/, experiments/ from the checkout)

# JAX only makes the reset states; hand its memory back before Warp allocates the big batch.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
os.environ.setdefault("XLA_PYTHON_CLIENT_ALLOCATOR", "platform")

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402
from atmom._io import atomic_write_bytes  # noqa: E402
from atmom.cli import positive_int  # noqa: E402


def reset_states(env, n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """qpos, qvel, act and ctrl of ``n`` resets of ``env`` (an ``impl="warp"`` env, whose
    ``naconmax`` covers ``n``), as host arrays."""
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), n))
    d = state.pipeline_state
    out = {k: np.asarray(getattr(d, k)) for k in ("qpos", "qvel", "act", "ctrl")}
    del state, d
    jax.clear_caches()
    return out


def _flatten(trace: dict, depth: int = 0, out: list | None = None) -> list:
    """[(depth, name, total seconds)] of an ``EventTracer.trace()`` tree, in call order."""
    out = [] if out is None else out
    for name, (events, sub) in trace.items():
        out.append((depth, name, float(sum(events)) / 1e3))  # Warp reports milliseconds
        _flatten(sub, depth + 1, out)
    return out


def profile(task: str, nworld: int, contacts_per_env: int, njmax: int | None, steps: int,
            repeats: int, trace_steps: int, overrides: list[str], reset_batch: int,
            seed: int = 0) -> dict:
    # MuJoCo Warp: the [warp] extra
    import mujoco.mjx.third_party.mujoco_warp as mjw
    import warp as wp
    from mujoco.mjx.third_party.mujoco_warp._src import warp_util
    from mujoco.mjx.third_party.mujoco_warp._src.io import override_model

    n_reset = min(reset_batch, nworld)
    env = envs.make(task, impl="warp", naconmax=16 * n_reset, njmax=njmax)
    mjm, n_sub, njmax = env.mj_model, env.config.n_substeps, env.njmax
    m = mjw.put_model(mjm)
    # The env's warnings (envs/mjx_env.py: none for the XMLs' intended solver iteration caps, whose
    # printf per world would dominate the timing), so that the kernels are the MJX path's.
    m.opt.warn_overflow = int(env.mjx_model.opt._impl.warn_overflow)
    if overrides:  # first, so that a bad one fails fast
        override_model(m, overrides)
    states = reset_states(env, n_reset, seed)
    reps = -(-nworld // len(states["qpos"]))
    states = {k: np.ascontiguousarray(np.tile(v, (reps, 1))[:nworld]) for k, v in states.items()}
    d = mjw.put_data(mjm, mujoco.MjData(mjm), nworld=nworld, naconmax=contacts_per_env * nworld,
                     njmax=njmax)
    for k, v in states.items():
        if v.size:
            getattr(d, k).assign(wp.array(v.astype(np.float32), dtype=float))
    lo = wp.array(mjm.actuator_ctrlrange[:, 0].astype(np.float32), dtype=float)
    hi = wp.array(mjm.actuator_ctrlrange[:, 1].astype(np.float32), dtype=float)

    @wp.kernel
    def random_ctrl(seed: int, lo: wp.array(dtype=float), hi: wp.array(dtype=float),
                    ctrl: wp.array2d(dtype=float)):
        w, u = wp.tid()
        r = wp.rand_init(seed, w * ctrl.shape[1] + u)
        ctrl[w, u] = lo[u] + (hi[u] - lo[u]) * wp.randf(r)

    def env_step(i: int):
        wp.launch(random_ctrl, dim=(nworld, mjm.nu), inputs=[seed * 1_000_003 + i, lo, hi],
                  outputs=[d.ctrl])
        for _ in range(n_sub):
            mjw.step(m, d)

    t0 = time.perf_counter()
    env_step(0)  # loads (or builds) every kernel module
    wp.synchronize()
    first_s = time.perf_counter() - t0
    cuda = wp.get_device().is_cuda

    def run():
        for i in range(steps):
            env_step(1 + i)

    if cuda:  # one graph, as MJX launches it (and no per-kernel host overhead in the timing)
        with wp.ScopedCapture() as capture:
            run()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        wp.capture_launch(capture.graph) if cuda else run()
        wp.synchronize()
        best = min(best, time.perf_counter() - t0)

    trace = {}
    if cuda:  # the timers are CUDA events
        with warp_util.EventTracer(enabled=True) as tracer:
            for i in range(trace_steps):
                env_step(10_000 + i)
            wp.synchronize()
            trace = tracer.trace()
    per_step = 1.0 / (trace_steps * n_sub)
    rows = [(depth, name, s * per_step) for depth, name, s in _flatten(trace)]
    total = sum(s for depth, _, s in rows if depth == 0)
    nacon = int(d.nacon.numpy()[0])
    return {
        "task": task, "nworld": nworld, "contacts_per_env": contacts_per_env, "njmax": njmax,
        "overrides": overrides, "device": str(wp.get_device()), "first_step_s": first_s,
        "timed_as": "one CUDA graph" if cuda else "plain launches", "run_s": best,
        "physics_steps_per_s": nworld * steps * n_sub / best,
        "env_steps_per_s": nworld * steps / best, "contacts_per_env_now": nacon / nworld,
        "trace_ms_per_physics_step": [
            {"depth": depth, "stage": name, "ms": 1e3 * s, "share": s / total if total else 0.0}
            for depth, name, s in rows],
    }


def _report(r: dict) -> None:
    print(f"{r['task']}: nworld {r['nworld']}, {r['contacts_per_env']} contacts/env, njmax "
          f"{r['njmax']}, overrides {r['overrides'] or 'none'} on {r['device']}")
    print(f"  first step (kernel load/build) {r['first_step_s']:.1f} s; control steps as "
          f"{r['timed_as']}: {r['env_steps_per_s']:,.0f} env steps/s, "
          f"{r['physics_steps_per_s']:,.0f} physics "
          f"steps/s; contacts/env at the end {r['contacts_per_env_now']:.2f}")
    if not r["trace_ms_per_physics_step"]:
        print("  no stage trace: its timers are CUDA events")
        return
    print("  stage (ms per physics step, share of the step):")
    for row in r["trace_ms_per_physics_step"]:
        print(f"  {'  ' * row['depth']}{row['stage']:<{40 - 2 * row['depth']}} "
              f"{row['ms']:8.3f} {100 * row['share']:5.1f} %")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", choices=sorted(envs.ALIASES), default="qbchain")
    p.add_argument("--nworld", type=positive_int, default=262_144)
    p.add_argument("--contacts-per-env", type=positive_int, default=8)
    p.add_argument("--njmax", type=positive_int, default=None,
                   help="constraint rows per world (default: the env's Warp default)")
    p.add_argument("--steps", type=positive_int, default=10,
                   help="control steps in the timed graph")
    p.add_argument("--repeats", type=positive_int, default=3)
    p.add_argument("--trace-steps", type=positive_int, default=2)
    p.add_argument("--reset-batch", type=positive_int, default=16_384)
    p.add_argument("--override", action="append", default=[],
                   help='MuJoCo Warp model override, e.g. "opt.broadphase_filter = plane | obb"')
    p.add_argument("--json", help="also write the result here")
    args = p.parse_args(argv)
    try:
        import warp  # noqa: F401
    except ImportError:
        p.error("needs warp-lang (pip install warp-lang)")
    try:
        r = profile(args.task, args.nworld, args.contacts_per_env, args.njmax, args.steps,
                    args.repeats, args.trace_steps, args.override, args.reset_batch)
    except (KeyError, ValueError, AttributeError) as e:
        p.error(f"bad --override or buffer size: {e}")
    _report(r)
    if args.json:
        atomic_write_bytes(args.json, json.dumps(r, indent=1).encode())


if __name__ == "__main__":
    main()
