"""Internal pieces shared by the optimizer modules (not public API): hyperparameter checks that
pass traced values through, the leaves an optimizer updates, and ``_t_momentum_transform``, any
base method's ``_Rule`` with its first moment replaced by the t-momentum."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from atmom.optim import tmomentum
from atmom.optim.tmomentum import WeightRule

# A hyperparameter: a Python number, or an array (traced, e.g. under optax.inject_hyperparams).
Numeric = float | jax.Array
ScalarOrSchedule = float | jax.Array | optax.Schedule


def _concrete(x: Any) -> float | None:
    """The Python value of a hyperparameter if it is known now, else None (traced)."""
    try:
        return float(x)
    except (TypeError, jax.errors.ConcretizationTypeError):
        return None


def _check(name: str, value: Any, ok: Callable[[float], bool], rule: str) -> None:
    v = _concrete(value)
    if v is not None and not ok(v):
        raise ValueError(f"{name} must be {rule}, got {v}")


def _check_common(b1: Any, b2: Any, eps: Any, weight_rule: str) -> None:
    tmomentum.check_weight_rule(weight_rule)
    _check("b1", b1, lambda v: 0.0 < v < 1.0, "in (0, 1)")
    if weight_rule == "tnnls2020":
        # (2 b1 - 1) / b1 <= 0 would drive W to its floor at the first step.
        _check("b1", b1, lambda v: v > 0.5, 'in (0.5, 1) with weight_rule="tnnls2020"')
    _check("b2", b2, lambda v: 0.0 <= v < 1.0, "in [0, 1)")
    _check("eps", eps, lambda v: v > 0.0 and math.isfinite(v), "finite and > 0")


def _check_eps_dtype(name: str, value: Any, tree: Any) -> None:
    """Refuse a positive ``value`` that the dtype of a float leaf of ``tree`` flushes to zero
    (float16's 1e-8 in ``sqrt(v_hat) + eps`` is 0: 0 / 0 = NaN), as ``optax.adam`` does."""
    v = _concrete(value)
    if v is None or v <= 0.0:
        return
    for leaf in jax.tree.leaves(tree):
        dtype = jnp.result_type(leaf)
        if not jnp.issubdtype(dtype, jnp.floating):
            continue
        tiny = float(jnp.finfo(dtype).tiny)
        if v < tiny:
            raise ValueError(f"{name}={v:g} is below the smallest normal {dtype} number ({tiny:g}) "
                             f"and would be flushed to zero in the {dtype} optimizer state: use "
                             f"{name} >= {tiny:g} or float32 params")


def _dof_args(k_dof: Any, k_init: Any, dof_decay: Any, adaptive: bool) -> tuple[Any, Any]:
    """Validated ``(k0, dof_decay)``; ``dof_decay=None`` selects the fixed-dof version."""
    if adaptive:
        _check("k_init", k_init, lambda v: 0.0 < v < math.inf, "finite and > 0")
        _check("dof_decay", dof_decay, lambda v: 0.0 < v < 1.0, "in (0, 1)")
        return k_init, dof_decay
    _check("k_dof", k_dof, lambda v: v > 0.0, "> 0 (inf allowed)")
    return k_dof, None


def _live_leaves(leaves: Sequence[Any]) -> tuple[int, ...] | None:
    """Indices of the leaves an optimizer updates, or None when it is every leaf: integer,
    boolean and empty leaves pass through (a zero update, their statistics as they were)."""
    live = tuple(i for i, x in enumerate(leaves)
                 if jnp.issubdtype(jnp.result_type(x), jnp.inexact) and np.size(x) > 0)
    return None if len(live) == len(leaves) else live


def _take(xs: Any, live: tuple[int, ...] | None) -> Any:
    """The live entries of a list of leaves, or of a per-leaf vector (last axis)."""
    if live is None:
        return xs
    if isinstance(xs, list):
        return [xs[i] for i in live]
    return xs[..., np.asarray(live, np.int32)]


def _put(old: Any, live: tuple[int, ...] | None, new: Any) -> Any:
    """``old`` with its live entries replaced by ``new`` (lists of leaves or per-leaf vectors)."""
    if live is None:
        return new
    if isinstance(old, list):
        out = list(old)
        for i, x in zip(live, new, strict=True):
            out[i] = x
        return out
    return old.at[..., np.asarray(live, np.int32)].set(new)


class _Rule(NamedTuple):
    """What distinguishes one optimizer with a t-momentum first moment.

    init_nu: params -> the initial variance tree.
    finish: (grads, new_mu, old_mu, old_nu, count) -> (updates, new_nu, count + 1): the
        optimizer's own second moment and update (as optax writes them) on the live leaves.
    trace_form: the stored first moment is optax's trace ``m / (1 - b1)`` (SGD) rather than m.
    eps_terms: ``(name, value)`` of the constants ``finish`` adds in the params' dtype.
    """

    init_nu: Callable[[Any], Any]
    finish: Callable[..., tuple[Any, Any, jax.Array]]
    trace_form: bool = False
    eps_terms: tuple[tuple[str, Any], ...] = ()


def _saturate(tree: Any) -> Any:
    # Squares of |g| > ~1.8e19 overflow in float32; a saturated variance keeps the state finite.
    return jax.tree.map(lambda v: jnp.minimum(v, jnp.finfo(v.dtype).max), tree)


def _first_moment(g_leaves, mu_leaves, nu_leaves, stats, *, b1, eps, dof_decay, weight_rule,
                  trace_form, reduction="auto"):
    """The t-momentum step on lists of leaves; with ``trace_form`` the moments are traces."""
    # For a trace T, D is a statement about the mean m = (1 - b1) T, not about T.
    means = [(1 - b1) * t for t in mu_leaves] if trace_form else mu_leaves
    step = tmomentum.t_momentum(g_leaves, means, nu_leaves, stats, b1=b1, eps=eps,
                                dof_decay=dof_decay, weight_rule=weight_rule, reduction=reduction)
    if not trace_form:
        return step.mu, step.stats
    beta, one_minus, _ = tmomentum.momentum_coefficients(stats.weight_sum, step.weight,
                                                         step.stats.k, b1, weight_rule)
    # Exactly 1 at k = inf, so the trace is g + b1 T bit for bit, as optax.trace computes it.
    gain = jnp.where(jnp.isinf(step.stats.k), 1.0, one_minus / (1 - b1)).astype(jnp.float32)
    new = [gain[i].astype(g.dtype) * g + beta[i].astype(t.dtype) * t
           for i, (g, t) in enumerate(zip(g_leaves, mu_leaves, strict=True))]
    return new, step.stats


def _t_momentum_transform(rule: _Rule, b1: Any, eps: Any, k0: Any, dof_decay: Any | None,
                          mu_dtype: Any, weight_rule: WeightRule, states: tuple[type, type],
                          reduction: tmomentum.Reduction = "auto") -> optax.GradientTransformation:
    """Any optimizer ``rule`` with its first moment replaced by the t-momentum.

    ``dof_decay=None`` gives the fixed-dof version with state ``states[0]`` (fields count, mu, nu,
    weight_sum, k), otherwise the adaptive one with ``states[1]`` (count, mu, nu, weight_sum,
    z_mean, z_var, k). ``reduction`` is how D is summed (:func:`atmom.optim.tmomentum.t_momentum`).
    """
    if reduction not in tmomentum.REDUCTIONS:
        raise ValueError(f"reduction must be one of {tmomentum.REDUCTIONS}, got {reduction!r}")
    adaptive = dof_decay is not None
    fixed_state, adaptive_state = states
    mu_dtype = None if mu_dtype is None else jax.dtypes.canonicalize_dtype(mu_dtype)

    def make_state(count, mu, nu, stats):
        if adaptive:  # TMomentumStats' fields in the states' order
            return adaptive_state(count, mu, nu, *stats)
        return fixed_state(count, mu, nu, stats.weight_sum, stats.k)

    def init_fn(params):
        for name, value in rule.eps_terms:
            _check_eps_dtype(name, value, params)
        mu = optax.tree.zeros_like(params, dtype=mu_dtype)
        nu = rule.init_nu(params)
        sizes = tmomentum.leaf_sizes(jax.tree.leaves(params))
        stats = tmomentum.init_stats(sizes, b1, k0, adaptive=adaptive)
        return make_state(jnp.zeros([], jnp.int32), mu, nu, stats)

    def update_fn(updates, state, params=None):
        del params
        g_all, treedef = jax.tree.flatten(updates)
        mu_all, nu_all = treedef.flatten_up_to(state.mu), treedef.flatten_up_to(state.nu)
        if adaptive:
            stats = tmomentum.TMomentumStats(state.weight_sum, state.z_mean, state.z_var, state.k)
        else:
            # The hyperparameter, not the stored copy: under optax.inject_hyperparams a new k_dof
            # must act from the next step on.
            zeros = jnp.zeros_like(state.weight_sum)
            stats = tmomentum.TMomentumStats(state.weight_sum, zeros, zeros,
                                             jnp.full_like(state.k, k0))
        live = _live_leaves(g_all)
        g, old_mu, old_nu = _take(g_all, live), _take(mu_all, live), _take(nu_all, live)
        new_mu, new_stats = _first_moment(g, old_mu, old_nu,
                                          jax.tree.map(lambda v: _take(v, live), stats), b1=b1,
                                          eps=eps, dof_decay=dof_decay, weight_rule=weight_rule,
                                          trace_form=rule.trace_form, reduction=reduction)
        out, nu, count = rule.finish(g, new_mu, old_mu, old_nu, state.count)
        mu = optax.tree.cast(new_mu, mu_dtype)
        nu = optax.tree.cast_like(_saturate(nu), old_nu)
        if live is not None:
            out = _put([jnp.zeros_like(x) for x in g_all], live, out)
            mu, nu = _put(mu_all, live, mu), _put(nu_all, live, nu)
            new_stats = jax.tree.map(lambda o, n: _put(o, live, n), stats, new_stats)
        unflat = lambda xs: jax.tree.unflatten(treedef, xs)
        return unflat(out), make_state(count, unflat(mu), unflat(nu), new_stats)

    return optax.GradientTransformation(init_fn, update_fn)


def _with_lr(tx: optax.GradientTransformation, learning_rate: ScalarOrSchedule,
             decay: tuple[Any, Any] | None = None) -> optax.GradientTransformationExtraArgs:
    """``chain(tx, scale_by_learning_rate(lr))``; with ``decay=(weight_decay, mask)`` the
    decoupled weight decay goes between them, where ``optax.adamw`` puts it."""
    middle = () if decay is None else (optax.add_decayed_weights(*decay),)
    return optax.chain(tx, *middle, optax.scale_by_learning_rate(learning_rate))
