"""The policy's loss and gradient as one hand-fused CPU kernel (``TrainConfig(grad_kernel="cpu")``).

:func:`value_and_grad` is a drop-in for ``jax.value_and_grad`` of the policy's mean Gaussian NLL
(:meth:`atmom.bc.policy.Policy.nll` on normalised observations) with respect to ``params["net"]``.
It runs the forward and backward passes of the Linear -> LayerNorm -> ReLU blocks and the
tanh-squashed log-std head as one XLA FFI call into C++ (``cpu_grad.cc`` beside this module):
AVX2/FMA register tiles for the products, LayerNorm, ReLU and the NLL fused into the passes over
one model's activations, which stay in the core's caches. Under ``jax.vmap`` (over seeds) the
call sees a leading model axis and spreads the models over XLA's intra-op threads. The optimizer
update stays in XLA.

Its numbers equal autodiff's to float32 rounding (sums run in another order), not bit for bit; a
model with a pre-activation within rounding of ReLU's kink can see a few gradients differ by more.
On the 2-core AMD EPYC CPU it takes about half the CPU time of XLA's step
(``docs/benchmarks.md``, "A hand-fused gradient kernel").

The C++ source is compiled with g++ on first use (``-O3 -march=native``: for the CPU it runs on)
into ``$ATMOM_CACHE_DIR/cpu_grad`` (default ``~/.cache/atmom/cpu_grad``, or under
``$XDG_CACHE_HOME``), one library per source, compiler, JAX and CPU, written under a temporary
name and renamed, so concurrent first uses never load a half-written file. Installing atmom needs
no compiler; only this path does. It needs an x86-64 CPU with AVX2 and FMA and JAX's CPU backend.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import pathlib
import platform
import shutil
import subprocess
import threading

import jax
import jax.numpy as jnp
import numpy as np
import optax

from atmom._io import atomic_path
from atmom.bc.policy import Policy
from atmom.bc.step_optimizers import StepHyper, step_hyper, unsupported_reason
from atmom.optim import tmomentum

SOURCE = pathlib.Path(__file__).with_name("cpu_grad.cc")
TARGET = "atmom_bc_cpu_grad"
STEP_TARGET = "atmom_bc_cpu_step"
COMPILER = "g++"
FLAGS = ("-O3", "-march=native", "-std=c++17", "-shared", "-fPIC")
_LN_EPS = 1e-6  # flax.linen.LayerNorm's default epsilon
_LANES = 8  # the kernel's batch is a multiple of this; other batches are padded

_lock = threading.Lock()
_registered = False


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return line
    except OSError:
        pass
    return ""


def unavailable_reason() -> str | None:
    """Why the kernel cannot be built or run here (one line), or None."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return f"grad_kernel='cpu' needs an x86-64 CPU, not {platform.machine() or 'unknown'}"
    flags = _cpu_flags().split()
    if flags and not {"avx2", "fma"} <= set(flags):
        return "grad_kernel='cpu' needs a CPU with AVX2 and FMA"
    if shutil.which(COMPILER) is None:
        return (f"grad_kernel='cpu' needs {COMPILER} on PATH to build its kernel on first use; "
                "install it or leave grad_kernel unset")
    return None


def cache_dir() -> pathlib.Path:
    root = os.environ.get("ATMOM_CACHE_DIR")
    if not root:
        xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        root = os.path.join(xdg, "atmom")
    return pathlib.Path(root) / "cpu_grad"


def _build_key() -> str:
    version = subprocess.run([COMPILER, "--version"], capture_output=True, text=True,
                             check=True).stdout.splitlines()[0]
    parts = [SOURCE.read_bytes().hex(), version, " ".join(FLAGS), jax.__version__,
             platform.machine(), _cpu_flags()]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]


def library() -> pathlib.Path:
    """The compiled kernel, built now unless the cache holds it."""
    reason = unavailable_reason()
    if reason is not None:
        raise RuntimeError(reason)
    path = cache_dir() / f"cpu_grad-{_build_key()}.so"
    if path.exists():
        return path
    with atomic_path(path, suffix=".so", mode=0o755) as tmp:
        cmd = [COMPILER, *FLAGS, "-isystem", jax.ffi.include_dir(), str(SOURCE), "-o", tmp]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode:
            err = done.stderr.strip().splitlines()
            raise RuntimeError(f"building the grad_kernel='cpu' kernel failed: {' '.join(cmd)}: "
                               f"{err[0] if err else 'exit ' + str(done.returncode)}")
    return path


def register() -> None:
    """Build (or find) the kernel and register it with XLA's CPU backend, once per process."""
    global _registered
    with _lock:
        if _registered:
            return
        lib = ctypes.cdll.LoadLibrary(str(library()))
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.AtmomBcGrad), platform="cpu")
        jax.ffi.register_ffi_target(STEP_TARGET, jax.ffi.pycapsule(lib.AtmomBcStep),
                                    platform="cpu")
        _registered = True


def check_usable() -> None:
    """Raise a one-line ValueError unless the kernel can run in this process (platform, g++,
    JAX's default backend); build and register it otherwise."""
    backend = jax.default_backend()
    reason = unavailable_reason()
    if reason is None and backend != "cpu":
        reason = f"grad_kernel='cpu' runs on JAX's CPU backend; the default backend is {backend}"
    if reason is not None:
        raise ValueError(reason)
    try:
        register()
    except (RuntimeError, OSError, subprocess.SubprocessError) as e:
        raise ValueError(str(e).splitlines()[0]) from e


def _kernel_keys(n_hidden: int) -> list[tuple[str, str]]:
    """The network's leaves ``(module, name)`` in the kernel's order: per hidden layer the
    Dense kernel and bias and the LayerNorm scale and bias, then the head's kernel and bias."""
    keys = []
    for i in range(n_hidden):
        keys += [(f"Dense_{i}", "kernel"), (f"Dense_{i}", "bias"),
                 (f"LayerNorm_{i}", "scale"), (f"LayerNorm_{i}", "bias")]
    return keys + [(f"Dense_{n_hidden}", "kernel"), (f"Dense_{n_hidden}", "bias")]


def _leaves(tree, keys) -> list:
    return [tree[a][b] for a, b in keys]


def _tree(leaves, keys) -> dict:
    out: dict = {}
    for (a, b), leaf in zip(keys, leaves, strict=True):
        out.setdefault(a, {})[b] = leaf
    return out


def _pad_batch(obs, actions, weights):
    """The batch padded to the kernel's lanes with zero-weight samples."""
    batch = obs.shape[-2]
    weights = jnp.ones(obs.shape[:-1], obs.dtype) if weights is None else weights
    pad = -batch % _LANES
    if pad:
        # The real samples are scaled so that the kernel's mean over the padded batch is the
        # mean over the real one.
        widths = [(0, 0)] * (obs.ndim - 2) + [(0, pad), (0, 0)]
        obs, actions = jnp.pad(obs, widths), jnp.pad(actions, widths)
        weights = jnp.pad(weights * ((batch + pad) / batch), widths[:-1])
    f32 = jnp.float32
    return obs.astype(f32), actions.astype(f32), weights.astype(f32)


def _net_attrs(policy: Policy) -> dict:
    return dict(log_std_min=np.float32(policy.log_std_min),
                log_std_max=np.float32(policy.log_std_max))


@functools.cache
def value_and_grad(policy: Policy):
    """``(net, obs, actions, weights=None) -> (loss, grads)``: the policy's mean NLL of
    ``actions`` at normalised ``obs (B, ds)`` (each sample's NLL times its weight, if given) and
    its gradient with respect to ``net``, as ``jax.value_and_grad`` of
    ``policy.nll`` gives them. vmap-able (over seeds: one call for all models)."""
    check_usable()
    keys = _kernel_keys(len(policy.hidden_sizes))
    attrs = dict(_net_attrs(policy), eps=np.float32(_LN_EPS))

    def vg(net, obs, actions, weights=None):
        leaves = [leaf.astype(jnp.float32) for leaf in _leaves(net, keys)]
        types = [jax.ShapeDtypeStruct(obs.shape[:-2], jnp.float32)]
        types += [jax.ShapeDtypeStruct(leaf.shape, jnp.float32) for leaf in leaves]
        call = jax.ffi.ffi_call(TARGET, types, vmap_method="broadcast_all")
        loss, *g = call(*_pad_batch(obs, actions, weights), *leaves, **attrs)
        return loss, _tree(g, keys)

    return vg


_MODES = {"adam": 0, "t_adam": 1, "at_adam": 2}
# The optimizer state's per-leaf vectors that the step call reads and writes, by field name.
_STATS_IN = {"adam": (), "t_adam": ("weight_sum",), "at_adam": ("weight_sum", "z_mean", "z_var")}
_STATS_OUT = {"adam": (), "t_adam": ("weight_sum",),
              "at_adam": ("weight_sum", "z_mean", "z_var", "k")}


def step_unsupported(optimizer, optimizer_kwargs) -> str | None:
    """Why ``grad_kernel="cpu_step"`` cannot run this optimizer, or None."""
    return unsupported_reason(optimizer, optimizer_kwargs, "grad_kernel='cpu_step'")


@functools.cache
def _step_fn(policy: Policy, hp: StepHyper):
    check_usable()
    keys = _kernel_keys(len(policy.hidden_sizes))
    net_shapes = jax.eval_shape(policy.init_net, jax.random.PRNGKey(0))
    paths = [(p[0].key, p[1].key) for p, _ in jax.tree_util.tree_flatten_with_path(net_shapes)[0]]
    # The per-leaf statistics are vectors in jax.tree.leaves order; the kernel's order is keys.
    perm = np.asarray([paths.index(k) for k in keys])
    inverse = np.argsort(perm)
    sizes = tmomentum.leaf_sizes(jax.tree.leaves(net_shapes))
    trigamma = np.asarray(tmomentum.trigamma_half(sizes)[perm], np.float32)
    mode = _MODES[hp.name]
    attrs = dict(
        _net_attrs(policy), ln_eps=np.float32(_LN_EPS), mode=np.int32(mode),
        rule=np.int32(tmomentum.WEIGHT_RULES.index(hp.weight_rule)),
        b1=np.float32(hp.b1), b2=np.float32(hp.b2),
        # 1 - b in double, then rounded: what optax's Python-float arithmetic gives.
        one_minus_b1=np.float32(1 - hp.b1), one_minus_b2=np.float32(1 - hp.b2),
        eps=np.float32(hp.eps), lr=np.float32(hp.lr),
        k_dof=np.float32(hp.k_dof if hp.k_dof is not None else np.inf),
        decay=np.float32(hp.dof_decay if hp.dof_decay is not None else 0.0),
        trigamma=trigamma,
    )
    stats_in, stats_out = _STATS_IN[hp.name], _STATS_OUT[hp.name]
    n = len(keys)

    def step(net, opt_state, obs, actions, weights=None):
        inner = opt_state[0]
        f32 = jnp.float32
        count = optax.safe_increment(inner.count)
        bc = jnp.stack([1 - hp.b1 ** count, 1 - hp.b2 ** count], axis=-1).astype(f32)
        p = [leaf.astype(f32) for leaf in _leaves(net, keys)]
        m = [leaf.astype(f32) for leaf in _leaves(inner.mu, keys)]
        v = [leaf.astype(f32) for leaf in _leaves(inner.nu, keys)]
        stats = [jnp.take(getattr(inner, name), perm, axis=-1) for name in stats_in]
        args = [*_pad_batch(obs, actions, weights), bc, *p, *m, *v, *stats]
        types = [jax.ShapeDtypeStruct(obs.shape[:-2], f32)]
        types += [jax.ShapeDtypeStruct(x.shape, f32) for x in (*p, *m, *v)]
        types += [jax.ShapeDtypeStruct(inner.weight_sum.shape, f32) for _ in stats_out]
        # Parameters, moments and statistics are updated in place where XLA can donate them.
        aliases = {4 + i: 1 + i for i in range(3 * n + len(stats_in))}
        call = jax.ffi.ffi_call(STEP_TARGET, types, vmap_method="broadcast_all",
                                input_output_aliases=aliases)
        loss, *out = call(*args, **attrs)
        new = {name: jnp.take(x, inverse, axis=-1)
               for name, x in zip(stats_out, out[3 * n:], strict=True)}
        if hp.name == "t_adam":
            new["k"] = jnp.full_like(inner.k, hp.k_dof)
        state = inner._replace(count=count, mu=_tree(out[n:2 * n], keys),
                               nu=_tree(out[2 * n:3 * n], keys), **new)
        return _tree(out[:n], keys), (state, *opt_state[1:]), loss

    return step


def make_step(policy: Policy, optimizer: str, optimizer_kwargs, learning_rate: float):
    """``(net, opt_state, obs, actions, weights=None) -> (net, opt_state, loss)``: one
    optimizer step of the policy on normalised ``obs (B, ds)``, the loss and gradients as
    :func:`value_and_grad` computes them and the optimizer's update of every leaf in the same C++
    call, while the model's gradients are still in the core's caches. vmap-able (one call for all
    models).

    ``opt_state`` is the state of ``atmom.bc.train``'s optimizer for the same name and kwargs
    (optax's ``adam`` or atmom's ``t_adam`` / ``at_adam``, chained with the learning rate; the
    :mod:`atmom.bc.step_optimizers`), and the result's state has the same structure, so
    checkpoints and ``atmom.dof_factors`` see no difference. Raises ``ValueError`` for another
    optimizer."""
    reason = step_unsupported(optimizer, optimizer_kwargs)
    if reason is not None:
        raise ValueError(reason)
    return _step_fn(policy, step_hyper(optimizer, dict(optimizer_kwargs), learning_rate))
