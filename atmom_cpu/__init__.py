"""An opt-in optimizer step for atmom's BC training: the policy's loss and gradients as one
hand-fused C++ kernel on the CPU, optionally with the Adam, t-Adam or At-Adam update inside it.

``make_step(policy, tx) -> step`` gives a step function for the trainer's plug-in point,
``atmom.bc.train.make_train(config, data, step=step)`` (also ``make_train_many``'s ``steps``,
``atmom.bc.fit.fit`` and ``atmom.bc.bcnd``). Nothing under ``atmom`` imports this package.

The kernel (``kernel.cc`` beside this module, built with g++ on first use: :mod:`atmom_cpu._build`)
runs the forward and backward passes of the Linear -> LayerNorm(eps 1e-6) -> ReLU blocks, the
tanh-squashed log-std head and the Gaussian NLL as one XLA FFI call: AVX2/FMA register tiles for
the products, LayerNorm, ReLU and the NLL fused into the passes over one model's activations,
which stay in the core's caches. Under ``jax.vmap`` (over seeds) the call sees a leading model
axis and spreads the models over XLA's intra-op threads. It re-implements that network, so
``make_step`` checks it against ``jax.value_and_grad`` of the *given* policy and the *given*
optimizer's update before handing it out, and refuses in one line on a mismatch. Its numbers
equal autodiff's to float32 rounding, not bit for bit. It needs an x86-64 CPU with AVX2 and FMA,
JAX's CPU backend and g++.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
import optax

from atmom.bc import step as core_step
from atmom.bc.policy import Policy
from atmom.optim import tmomentum
from atmom.optim.optimizers import optimizer_by_name
from atmom_cpu._build import STEP_TARGET, TARGET, check_usable, unavailable_reason
from atmom_cpu._optimizers import STEP_OPTIMIZERS, StepHyper, step_hyper, unsupported_reason

__all__ = ["STEP_OPTIMIZERS", "make_step", "unavailable_reason", "update_unsupported"]

_LN_EPS = 1e-6  # flax.linen.LayerNorm's default epsilon, which the kernel uses
_LANES = 8  # the kernel's batch is a multiple of this; other batches are padded
# What the kernel computes, for its refusals.
_NETWORK = ("Dense -> LayerNorm(1e-6) -> ReLU blocks, a tanh-squashed log-std head and the "
            "Gaussian NLL")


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
def _value_and_grad(policy: Policy):
    """``(net, obs, actions, weights=None) -> (loss, grads)``: the mean NLL of ``actions`` at
    normalised ``obs (B, ds)`` (each sample's NLL times its weight, if given) and its gradient with
    respect to ``net``, from the kernel. vmap-able (over seeds: one call for all models)."""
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


@functools.cache
def _step_fn(policy: Policy, hp: StepHyper):
    """``(net, opt_state, obs, actions, weights=None) -> (net, opt_state, loss)``: one step of
    the optimizer ``hp`` describes, its state optax's, in one kernel call. vmap-able."""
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


def update_unsupported(optimizer, optimizer_kwargs: Mapping) -> str | None:
    """Why ``make_step(..., update=(optimizer, optimizer_kwargs, lr))`` cannot apply this
    optimizer's update in the kernel (one line), or None."""
    return unsupported_reason(optimizer, optimizer_kwargs)


def make_step(policy: Policy, tx: optax.GradientTransformation, *,
              update: tuple[str, Mapping, float] | None = None) -> core_step.StepFn:
    """A step ``(net, opt_state, batch) -> (net, opt_state, loss)`` for
    ``atmom.bc.train.make_train(..., step=...)``, for ``policy`` trained with the optimizer
    ``tx`` (the trainer's ``config.make_optimizer()``).

    ``update=None``: the kernel gives the loss and gradients and ``tx`` updates, any optimizer.
    ``update=(name, optimizer_kwargs, learning_rate)`` of one of :data:`STEP_OPTIMIZERS` (``tx``
    being that optimizer): the kernel also applies the update, to each model while its gradients
    are in the core's caches, reading and writing ``tx``'s state.

    Before returning, three steps from the same states on random batches are checked against the
    built-in step, ``jax.value_and_grad`` of ``policy``'s NLL and ``tx``'s update (loss, every
    parameter's update and every state leaf); a ``ValueError`` names what differs."""
    check_usable()
    shapes = jax.eval_shape(policy.init_net, jax.random.PRNGKey(0))
    leaves = sorted(jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(shapes))
    want = sorted(f"['{a}']['{b}']" for a, b in _kernel_keys(len(policy.hidden_sizes)))
    if leaves != want:
        raise ValueError(f"atmom_cpu computes {_NETWORK}, with the leaves {want}; the given "
                         f"policy has {leaves}")
    if update is None:
        vg = _value_and_grad(policy)

        def grad_kernel_step(net, opt_state, batch):
            loss, grads = vg(net, *batch)
            updates, opt_state = tx.update(grads, opt_state, net)
            return optax.apply_updates(net, updates), opt_state, loss

        step = grad_kernel_step
    else:
        name, kwargs, lr = update
        reason = update_unsupported(name, kwargs)
        if reason is not None:
            raise ValueError(reason)
        own = optimizer_by_name(name)(learning_rate=lr, **kwargs)
        if jax.tree.structure(jax.eval_shape(own.init, shapes)) != jax.tree.structure(
                jax.eval_shape(tx.init, shapes)):
            raise ValueError(f"atmom_cpu's {name} update reads and writes {name}'s optimizer "
                             "state; the given optimizer's state is another")
        call = _step_fn(policy, step_hyper(name, dict(kwargs), lr))

        def update_kernel_step(net, opt_state, batch):
            return call(net, opt_state, *batch)

        step = update_kernel_step
    problem = _self_check(policy, tx, step)
    if problem is not None:
        raise ValueError(f"atmom_cpu's step differs from jax.value_and_grad of the given policy "
                         f"and the given optimizer's update: {problem} (it computes {_NETWORK}"
                         + ("" if update is None else f" and {update[0]}'s update") + ")")
    return step


def _self_check(policy: Policy, tx, step) -> str | None:
    """What differs between ``step`` and the built-in one over three steps on random weighted
    batches of 13 samples (padded in the kernel), each from the built-in run's state; or None.
    Parameters are compared by their updates, each leaf by its norm (float32 rounding of a few
    elements near ReLU's kink or Adam's eps moves a leaf's norm far less than 1 %)."""
    rng = np.random.default_rng(0)
    net = policy.init_net(jax.random.PRNGKey(0))
    state = tx.init(net)
    ours, reference = jax.jit(step), jax.jit(core_step.make_step(policy, tx))
    for i in range(1, 4):
        draw = lambda *shape, f=rng.normal: jnp.asarray(f(size=shape), jnp.float32)
        batch = core_step.Batch(draw(13, policy.obs_dim), 0.5 * draw(13, policy.action_dim),
                                draw(13, f=lambda size: rng.uniform(0.5, 1.5, size)))
        got, want = ours(net, state, batch), reference(net, state, batch)
        if not np.isclose(got[2], want[2], rtol=1e-4, atol=1e-6):
            return f"the loss is {float(got[2]):.6g}, not {float(want[2]):.6g} (step {i})"
        if jax.tree.structure(got[:2]) != jax.tree.structure(want[:2]):
            return f"its optimizer state is {jax.tree.structure(got[1])} (step {i})"
        delta = lambda new, old=net: jax.tree.map(jnp.subtract, new, old)
        pairs = zip(jax.tree_util.tree_leaves_with_path((delta(want[0]), want[1])),
                    jax.tree.leaves((delta(got[0]), got[1])), jax.tree.leaves((net, want[1])),
                    strict=True)
        for (path, w), g, base in pairs:
            where = ("net" if path[0].idx == 0 else "opt_state") + jax.tree_util.keystr(path[1:])
            w, g, base = np.asarray(w), np.asarray(g), np.asarray(base)
            if g.shape != w.shape or g.dtype != w.dtype:
                return f"{where} is {g.dtype}{g.shape}, not {w.dtype}{w.shape} (step {i})"
            err = np.linalg.norm((g - w).astype(np.float64).ravel())
            floor = 4 * np.finfo(np.float32).eps * np.linalg.norm(base.astype(np.float64).ravel())
            if err > 1e-2 * np.linalg.norm(w.astype(np.float64).ravel()) + floor:
                return f"{where} differs (step {i})"
        net, state = want[0], want[1]
    return None
