r"""t-Adam and At-Adam as optax gradient transformations.

Adam with its first moment replaced by the t-momentum of :mod:`atmom.optim.tmomentum` (fixed
or online-estimated degrees of freedom); everything else is ``optax.scale_by_adam``:

.. math::

    m_t &= \text{t-momentum}(g_t, m_{t-1}, v_{t-1})
        \quad\text{(see } \texttt{atmom.optim.tmomentum}\text{)} \\
    v_t &= \beta_2 v_{t-1} + (1 - \beta_2) g_t^2 \\
    \hat m_t &= m_t / (1 - \beta_1^t), \qquad \hat v_t = v_t / (1 - \beta_2^t) \\
    u_t &= \hat m_t / (\sqrt{\hat v_t} + \epsilon)

With ``k_dof=inf`` the result is bit-identical to ``optax.scale_by_adam``, except that :math:`v`
saturates at the largest value of its dtype where Adam's would overflow. All numeric
hyperparameters are traced, so ``optax.inject_hyperparams`` works on every alias; ``weight_rule``
is static. A non-finite gradient propagates into the state, as in ``optax.adam``.

References:
    Ilboudo, Kobayashi, Sugimoto, "Robust stochastic gradient descent with Student-t distribution
    based first-order momentum", IEEE TNNLS 2020.
    Ilboudo, Kobayashi, Sugimoto, "Adaptive t-momentum-based optimization for unknown ratio of
    outliers in amateur data in imitation learning", IROS 2021.
    Kingma, Ba, "Adam: a method for stochastic optimization", ICLR 2015.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from types import MappingProxyType
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from atmom.optim import tmomentum
from atmom.optim._common import (
    Numeric,
    ScalarOrSchedule,
    _check_common,
    _dof_args,
    _live_leaves,
    _put,
    _Rule,
    _t_momentum_transform,
    _take,
    _with_lr,
)
from atmom.optim.tmomentum import WeightRule


class ScaleByTAdamState(NamedTuple):
    """State of :func:`scale_by_t_adam`; ``weight_sum`` and ``k`` are float32 vectors with one
    entry per parameter leaf, in ``jax.tree.leaves(params)`` order (:func:`dof_factors`)."""

    count: jax.Array
    mu: optax.Updates
    nu: optax.Updates
    weight_sum: jax.Array
    k: jax.Array


class ScaleByAtAdamState(NamedTuple):
    """State of :func:`scale_by_at_adam`; ``weight_sum`` (:math:`W`), ``z_mean`` (:math:`\\bar z`),
    ``z_var`` (:math:`\\tilde z`) and ``k`` are float32 vectors, one entry per parameter leaf."""

    count: jax.Array
    mu: optax.Updates
    nu: optax.Updates
    weight_sum: jax.Array
    z_mean: jax.Array
    z_var: jax.Array
    k: jax.Array


_T_STATES = (ScaleByTAdamState, ScaleByAtAdamState)


def adam_second_moment(g: jax.Array, v: jax.Array, b2: Any) -> jax.Array:
    """Adam's :math:`v \\leftarrow (1 - \\beta_2) g^2 + \\beta_2 v` of one leaf, elementwise, in
    the operations of ``optax.scale_by_adam``, saturating at the largest value of ``v``'s dtype
    (shared by the optax rule here and the fused BC step's kernels)."""
    return jnp.minimum((1 - b2) * (g * g) + b2 * v, jnp.finfo(v.dtype).max)


def adam_direction(m: jax.Array, v: jax.Array, bc1: jax.Array, bc2: jax.Array,
                   eps: Any) -> jax.Array:
    """Adam's update direction :math:`\\hat m / (\\sqrt{\\hat v} + \\epsilon)` of one leaf,
    elementwise, with the bias corrections ``bc1 = 1 - b1**t`` and ``bc2 = 1 - b2**t`` divided
    out in the moments' dtypes as ``optax.tree.bias_correction`` does."""
    m_hat = m / jnp.asarray(bc1).astype(m.dtype)
    v_hat = v / jnp.asarray(bc2).astype(v.dtype)
    return m_hat / (jnp.sqrt(v_hat) + eps)


def _adam_rule(b1: Any, b2: Any, eps: Any) -> _Rule:
    def finish(g, mu, old_mu, nu, count):
        del old_mu
        # The operations of optax.scale_by_adam, so k = inf is bit-identical. Saturating before
        # the update too (m / sqrt(inf) = 0 otherwise) keeps a huge gradient's step from freezing.
        nu = jax.tree.map(lambda g_leaf, v: adam_second_moment(g_leaf, v, b2), g, nu)
        count_inc = optax.safe_increment(count)
        bc1, bc2 = 1 - b1**count_inc, 1 - b2**count_inc
        out = jax.tree.map(lambda m, v: adam_direction(m, v, bc1, bc2, eps), mu, nu)
        return out, nu, count_inc

    return _Rule(optax.tree.zeros_like, finish, eps_terms=(("eps", eps),))


def _scale_by_t_adam_family(b1, b2, eps, k_dof, k_init, dof_decay, mu_dtype, weight_rule,
                            adaptive: bool, reduction="auto") -> optax.GradientTransformation:
    _check_common(b1, b2, eps, weight_rule)
    k0, decay = _dof_args(k_dof, k_init, dof_decay, adaptive)
    return _t_momentum_transform(_adam_rule(b1, b2, eps), b1, eps, k0, decay, mu_dtype,
                                 weight_rule, _T_STATES, reduction)


def scale_by_t_adam(b1: Numeric = 0.9, b2: Numeric = 0.999,
                    eps: Numeric = 1e-8, k_dof: Numeric = 1.0,
                    mu_dtype: Any | None = None, *, weight_rule: WeightRule = "iros2021",
                    reduction: tmomentum.Reduction = "auto") -> optax.GradientTransformation:
    r"""Rescale updates by t-Adam: Adam with a Student-t weighted first moment of fixed dof
    :math:`\nu = k_{dof} d` per leaf of size :math:`d` (equations: :mod:`atmom.optim.tmomentum`).

    Args:
        b1: decay of the first moment, in (0, 1).
        b2: decay of the second moment, in [0, 1).
        eps: added to :math:`\sqrt{\hat v}` in the update and to :math:`v` in :math:`D`.
        k_dof: dof factor :math:`k > 0`; ``float('inf')`` gives ``optax.scale_by_adam`` exactly.
        mu_dtype: dtype of the first moment (``None``: that of the params), as in optax.
        weight_rule: ``"iros2021"`` (default: :math:`W \leftarrow \beta_1 (W + w)`, Algorithm 1,
            the authors' ``TAdam``) or ``"tnnls2020"``, see :mod:`atmom.optim.tmomentum`.
        reduction: how the per-leaf :math:`D` are summed (``"auto"``, ``"per_leaf"``, ``"fused"``:
            :func:`atmom.optim.tmomentum.t_momentum`), the same to float32 rounding.

    Returns:
        An ``optax.GradientTransformation`` with state :class:`ScaleByTAdamState`.

    References:
        Ilboudo, Kobayashi, Sugimoto, IEEE TNNLS 2020, Algorithm 1 (t-Adam).
    """
    return _scale_by_t_adam_family(b1, b2, eps, k_dof, None, None, mu_dtype, weight_rule, False,
                                   reduction)


def scale_by_at_adam(b1: Numeric = 0.9, b2: Numeric = 0.999, eps: Numeric = 1e-8,
                     k_init: Numeric = 1.0, dof_decay: Numeric = 0.999, mu_dtype: Any | None = None,
                     *, weight_rule: WeightRule = "iros2021",
                     reduction: tmomentum.Reduction = "auto") -> optax.GradientTransformation:
    r"""Rescale updates by At-Adam: t-Adam whose dof factor is estimated online per leaf.

    Each step updates Aeschliman's statistics :math:`\tilde z, \bar z` with
    :math:`z = \log(D + \epsilon)`, computes :math:`k`, then weights this step's gradient with the
    new :math:`\nu = k d` (Algorithm 1 of Ilboudo et al. 2021; :mod:`atmom.optim.tmomentum`).
    :math:`W, \bar z, \tilde z` persist in the state from step to step.

    Args:
        b1, b2, mu_dtype, weight_rule, reduction: as in :func:`scale_by_t_adam`.
        eps: added to :math:`\sqrt{\hat v}`, to :math:`v` in :math:`D`, inside the log, and the
            floor of :math:`b` in the estimator.
        k_init: initial dof factor :math:`k_0 > 0` (finite).
        dof_decay: :math:`\lambda \in (0, 1)`, decay of the estimator's running moments.

    Returns:
        An ``optax.GradientTransformation`` with state :class:`ScaleByAtAdamState`.

    References:
        Ilboudo, Kobayashi, Sugimoto, IROS 2021, Algorithm 1 (At-Adam).
        Aeschliman, Park, Kak, ECCV 2010 (the dof estimator).
    """
    return _scale_by_t_adam_family(b1, b2, eps, None, k_init, dof_decay, mu_dtype, weight_rule,
                                   True, reduction)


def t_adam(learning_rate: ScalarOrSchedule, b1: Numeric = 0.9, b2: Numeric = 0.999,
           eps: Numeric = 1e-8, k_dof: Numeric = 1.0, mu_dtype: Any | None = None, *,
           weight_rule: WeightRule = "iros2021") -> optax.GradientTransformationExtraArgs:
    """t-Adam: ``chain(scale_by_t_adam(...), scale_by_learning_rate(learning_rate))``.

    Args:
        learning_rate: a float or an optax schedule.
        b1, b2, eps, k_dof, mu_dtype, weight_rule: see :func:`scale_by_t_adam`.

    Examples:
        >>> import jax.numpy as jnp, atmom, optax
        >>> tx = atmom.t_adam(1e-3)
        >>> params = {"w": jnp.ones(3)}
        >>> state = tx.init(params)
        >>> updates, state = tx.update({"w": jnp.ones(3)}, state)
        >>> params = optax.apply_updates(params, updates)
    """
    return _with_lr(scale_by_t_adam(b1, b2, eps, k_dof, mu_dtype, weight_rule=weight_rule),
                    learning_rate)


def at_adam(learning_rate: ScalarOrSchedule, b1: Numeric = 0.9, b2: Numeric = 0.999,
            eps: Numeric = 1e-8, k_init: Numeric = 1.0, dof_decay: Numeric = 0.999,
            mu_dtype: Any | None = None, *,
            weight_rule: WeightRule = "iros2021") -> optax.GradientTransformationExtraArgs:
    """At-Adam: ``chain(scale_by_at_adam(...), scale_by_learning_rate(learning_rate))``.

    Args:
        learning_rate: a float or an optax schedule.
        b1, b2, eps, k_init, dof_decay, mu_dtype, weight_rule: see :func:`scale_by_at_adam`.
    """
    return _with_lr(scale_by_at_adam(b1, b2, eps, k_init, dof_decay, mu_dtype,
                                     weight_rule=weight_rule), learning_rate)


def t_adamw(learning_rate: ScalarOrSchedule, b1: Numeric = 0.9,
            b2: Numeric = 0.999, eps: Numeric = 1e-8,
            k_dof: Numeric = 1.0, mu_dtype: Any | None = None,
            weight_decay: Numeric = 1e-4,
            mask: Any | Callable[[optax.Params], Any] | None = None, *,
            weight_rule: WeightRule = "iros2021") -> optax.GradientTransformationExtraArgs:
    """t-Adam with decoupled weight decay, with ``optax.adamw``'s semantics: the update is
    ``-lr * (t_adam_direction + weight_decay * params)``, ``mask`` (a tree of bools or a callable
    of the params) selects the leaves that decay."""
    return _with_lr(scale_by_t_adam(b1, b2, eps, k_dof, mu_dtype, weight_rule=weight_rule),
                    learning_rate, (weight_decay, mask))


def at_adamw(learning_rate: ScalarOrSchedule, b1: Numeric = 0.9, b2: Numeric = 0.999,
             eps: Numeric = 1e-8, k_init: Numeric = 1.0, dof_decay: Numeric = 0.999,
             mu_dtype: Any | None = None, weight_decay: Numeric = 1e-4,
             mask: Any | Callable[[optax.Params], Any] | None = None, *,
             weight_rule: WeightRule = "iros2021") -> optax.GradientTransformationExtraArgs:
    """At-Adam with decoupled weight decay, as :func:`t_adamw`."""
    return _with_lr(scale_by_at_adam(b1, b2, eps, k_init, dof_decay, mu_dtype,
                                     weight_rule=weight_rule), learning_rate, (weight_decay, mask))


def _is_t_state(x: Any) -> bool:
    # Other modules' states opt in with a class attribute ``per_leaf_dof = True`` and a float32
    # vector field ``k``, one entry per params leaf.
    return isinstance(x, _T_STATES) or (isinstance(x, tuple)
                                        and getattr(type(x), "per_leaf_dof", False) is True)


def _t_states_with_path(state: optax.OptState) -> list[tuple[tuple, Any]]:
    """``(path, t-momentum state)`` pairs inside ``state``, in tree order, through any wrapper:
    the paths of the named-tuple fields ``k`` (``optax.tree_utils``), then the tuples of those
    class names that :func:`_is_t_state` accepts (another optimizer's ``k`` is not a dof)."""
    tu = optax.tree_utils
    found_k = tu.tree_get_all_with_path(
        state, "k", filtering=lambda path, _: isinstance(path[-1], tu.NamedTupleKey))
    k_paths = [tuple(path[:-1]) for path, _ in found_k]
    by_path = {}
    for name in dict.fromkeys(path[-1].tuple_name for path, _ in found_k):
        by_path.update((tuple(p), node) for p, node in tu.tree_get_all_with_path(state, name)
                       if _is_t_state(node))
    return [(path, by_path[path]) for path in k_paths if path in by_path]


def t_momentum_states(state: optax.OptState) -> list[Any]:
    """All t-momentum states (also those of ``atmom.optim.family``, ``per_example``, ``adaterm``)
    inside an optimizer state, in tree order."""
    return [node for _, node in _t_states_with_path(state)]


def dof_factors(state: optax.OptState, like: Any | None = None) -> Any | None:
    """The per-leaf dof factors :math:`k` of the t-momentum state anywhere inside ``state``
    (chains, ``optax.inject_hyperparams``, ``MultiSteps``, ...): t-Adam's fixed ``k_dof``, At-Adam's
    current estimates, as a float32 vector (one entry per params leaf in ``jax.tree.leaves``
    order, after any leading vmap axes) or, given ``like`` (a tree shaped like the params), as a
    tree of that structure; ``None`` if the state holds no t-momentum state.

    Raises:
        ValueError: if the state holds several t-momentum states (use :func:`t_momentum_states`),
            or ``like`` has a different number of leaves.
    """
    found = _t_states_with_path(state)
    if not found:
        return None
    if len(found) > 1:
        where = ", ".join(jax.tree_util.keystr(path) or "state" for path, _ in found)
        raise ValueError(f"state holds {len(found)} t-momentum states ({where}); use "
                         "atmom.t_momentum_states(state)")
    k = found[0][1].k
    if like is None:
        return k
    treedef = jax.tree.structure(like)
    n = np.shape(k)[-1]
    if treedef.num_leaves != n:
        raise ValueError(f"like has {treedef.num_leaves} leaves but the state has {n}")
    return jax.tree.unflatten(treedef, [k[..., i] for i in range(n)])


def student_t_weights(grads: Any, state: optax.OptState, new_state: optax.OptState, *,
                      eps: Numeric = 1e-8, reduction: tmomentum.Reduction = "auto") -> jax.Array:
    r"""The Student-t weights :math:`w` per leaf that a t-Adam or At-Adam step gave ``grads``.

    A pure recompute, for diagnostics (the state does not keep :math:`w`), from the state before
    the step (:math:`m_{t-1}` and Adam's not bias-corrected :math:`v_{t-1}`) and ``grads``,

    .. math::

        D = \sum_j \frac{(g_j - m_{t-1,j})^2}{v_{t-1,j} + \epsilon}, \qquad
        w = \frac{\nu_t + d}{\nu_t + D}, \quad \nu_t = k_t d

    (lines 2 and 8 of Algorithm 1) with :math:`k_t` from the state after the step. It calls the
    update's own functions, so with the optimizer's ``eps`` and ``reduction`` the values are the
    update's; the states may sit inside any wrapper :func:`dof_factors` sees through.

    ``grads`` are what the transformation received this step, ``state`` and ``new_state`` the
    optimizer states before and after it. Returns a float32 vector, one :math:`w` per leaf in
    ``jax.tree.leaves`` order (1 where :math:`k = \infty`, and for integer and empty leaves).

    Raises:
        ValueError: unless both states hold exactly one t-Adam / At-Adam state.
    """
    found = []
    for name, s in (("state", state), ("new_state", new_state)):
        states = t_momentum_states(s)
        if len(states) != 1 or not isinstance(states[0], _T_STATES):
            raise ValueError(f"student_t_weights needs one t-Adam or At-Adam state in {name}, "
                             f"found {[type(x).__name__ for x in states] or 'none'}")
        found.append(states[0])
    old, new = found
    g_leaves, treedef = jax.tree.flatten(grads)
    live = _live_leaves(g_leaves)
    g_leaves, mu_leaves, nu_leaves = (_take(x, live) for x in (
        g_leaves, treedef.flatten_up_to(old.mu), treedef.flatten_up_to(old.nu)))
    dist = tmomentum.leaf_mahalanobis_sq(g_leaves, mu_leaves, nu_leaves, eps, reduction)
    w = tmomentum.student_t_weight(dist, _take(new.k, live), tmomentum.leaf_sizes(g_leaves))
    return _put(jnp.ones_like(new.k), live, w)


# The registry's optimizers that take per-example gradients (a batch gradient fails at update).
PER_EXAMPLE = frozenset({"per_example_t_adam", "per_example_at_adam"})
# Every optimizer a config or a command line may name: name -> (module, factory), each factory
# taking ``learning_rate`` first; resolved lazily, so that naming one imports only its module.
OPTIMIZER_REGISTRY: MappingProxyType[str, tuple[str, str]] = MappingProxyType({
    name: (module, name) for module, names in (
        ("optax", ("adam", "sgd", "adabelief", "yogi", "radam")),
        ("atmom.optim.optimizers", ("t_adam", "at_adam", "t_adamw", "at_adamw")),
        ("atmom.optim.family", ("t_sgd", "at_sgd", "t_adabelief", "at_adabelief", "t_yogi",
                                "at_yogi", "t_radam", "at_radam")),
        ("atmom.optim.adaterm", ("adaterm",)),
        ("atmom.optim.per_example", ("per_example_t_adam", "per_example_at_adam")),
    ) for name in names
})


def optimizer_by_name(name: str) -> Callable[..., optax.GradientTransformation]:
    """The factory registered under ``name`` in :data:`OPTIMIZER_REGISTRY`.

    Raises:
        ValueError: for an unknown name (the message lists the known ones).
    """
    if name not in OPTIMIZER_REGISTRY:
        raise ValueError(f"unknown optimizer {name!r}; known: {', '.join(OPTIMIZER_REGISTRY)}")
    module, attr = OPTIMIZER_REGISTRY[name]
    return getattr(importlib.import_module(module), attr)
