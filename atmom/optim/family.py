r"""The t-momentum applied to more optax optimizers: SGD with momentum, AdaBelief, Yogi, RAdam.

Each optimizer keeps its own second moment and update rule exactly as optax defines them and only
replaces the first moment's exponential average by the t-momentum of :mod:`atmom.optim.tmomentum`
(fixed dof factor ``k_dof`` for the ``t_*`` versions, Aeschliman's online estimate for the
``at_*`` versions). Per leaf of size :math:`d`, with :math:`\sigma^2` the optimizer's own
variance estimate *before* this step,

.. math::

    D = \sum_j \frac{(g_j - m_j)^2}{\sigma^2_j + \epsilon}, \qquad
    w = \frac{\nu + d}{\nu + D},\ \nu = k d, \qquad
    m \leftarrow \frac{W}{W + w} m + \frac{w}{W + w} g

and :math:`W` as in :mod:`atmom.optim.tmomentum`. With ``k_dof=inf`` the weight is 1, the mixing
coefficients are exactly :math:`\beta_1, 1-\beta_1` and every optimizer here is bit-identical to
its optax counterpart (Yogi's from optax 0.2.9 on, which starts its first moment at 0).

The second moments and updates (optax 0.2 definitions):

* **SGD with momentum** (``optax.sgd(lr, momentum)``, i.e. ``optax.trace``): the trace
  :math:`T \leftarrow g + \mu T` is an unnormalised average, :math:`T = m / (1 - \mu)`, so the
  t-momentum acts on :math:`m = (1-\mu) T` and the stored trace becomes
  :math:`T \leftarrow \beta T + \frac{1-\beta}{1-\mu} g` (which is :math:`g + \mu T` when
  :math:`w \equiv 1`). Plain SGD has no variance, but :math:`D` needs one, so the state keeps an
  EMA of the squared deviations from the previous mean (the ones :math:`D` normalises),
  :math:`\sigma^2 \leftarrow \beta_2 \sigma^2 + (1 - \beta_2)(g - m)^2`, as the authors' generic
  t-momentum does. The update is the trace itself.
* **AdaBelief** (Zhuang et al. 2020): :math:`s \leftarrow \beta_2 s + (1-\beta_2)(g - m_t)^2 +
  \epsilon_{root}` with the *new* first moment; update
  :math:`\hat m / (\sqrt{\hat s} + \epsilon)`. Its variance :math:`s` is the natural
  :math:`\sigma^2` of the t-momentum.
* **Yogi** (Zaheer et al. 2018): :math:`v \leftarrow v - (1-\beta_2)\,\mathrm{sign}(v - g^2)\,
  g^2`, :math:`v_0 =` ``initial_accumulator_value``; update
  :math:`\hat m / (\sqrt{\hat v + \epsilon_{root}} + \epsilon)`.
* **RAdam** (Liu et al. 2020): Adam's :math:`v`; with :math:`\rho_\infty = 2/(1-\beta_2) - 1` and
  :math:`\rho_t = \rho_\infty - 2 t \beta_2^t / (1 - \beta_2^t)` the update is
  :math:`r_t \hat m / (\sqrt{\hat v + \epsilon_{root}} + \epsilon)` when
  :math:`\rho_t \ge` ``threshold``, else :math:`\hat m`, with
  :math:`r_t = \sqrt{(\rho_t-4)(\rho_t-2)\rho_\infty / ((\rho_\infty-4)(\rho_\infty-2)\rho_t)}`.

:math:`\epsilon` (the optimizer's own ``eps``) also regularises :math:`D` and the dof estimator,
as in t-Adam. Numerics, traced hyperparameters and the keyword-only ``weight_rule`` are those of
:mod:`atmom.optim.optimizers`. Nesterov momentum is not offered.

References:
    Ilboudo, Kobayashi, Sugimoto, IEEE TNNLS 2020 (t-momentum); IROS 2021 (At-momentum).
    Zhuang et al., "AdaBelief optimizer: adapting stepsizes by the belief in observed
    gradients", NeurIPS 2020.
    Zaheer et al., "Adaptive methods for nonconvex optimization", NeurIPS 2018 (Yogi).
    Liu et al., "On the variance of the adaptive learning rate and beyond", ICLR 2020 (RAdam).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from atmom.optim._common import (
    Numeric,
    ScalarOrSchedule,
    _check,
    _check_common,
    _dof_args,
    _Rule,
    _t_momentum_transform,
    _with_lr,
)
from atmom.optim.tmomentum import WeightRule


class TMomentumState(NamedTuple):
    """State of the fixed-dof transformations here: ``mu`` the first moment (for SGD the trace,
    optax's ``TraceState.trace``), ``nu`` the optimizer's variance estimate, ``weight_sum`` and
    ``k`` float32 vectors with one entry per parameter leaf, as in :class:`atmom.ScaleByTAdamState`.
    """

    count: jax.Array
    mu: optax.Updates
    nu: optax.Updates
    weight_sum: jax.Array
    k: jax.Array

    # Lets atmom.dof_factors / t_momentum_states find this state (see atmom.optim.optimizers).
    per_leaf_dof = True


class AtMomentumState(NamedTuple):
    """State of the adaptive-dof transformations here (``scale_by_at_sgd`` ...); the fields of
    :class:`atmom.ScaleByAtAdamState`."""

    count: jax.Array
    mu: optax.Updates
    nu: optax.Updates
    weight_sum: jax.Array
    z_mean: jax.Array
    z_var: jax.Array
    k: jax.Array

    per_leaf_dof = True


def _transform(rule: _Rule, b1, b2, eps, k_dof, k_init, dof_decay, weight_rule: WeightRule,
               adaptive: bool, mu_dtype=None, eps_root=None) -> optax.GradientTransformation:
    """``rule`` as a t-momentum transformation (fixed dof ``k_dof``, or ``adaptive``), after the
    hyperparameters' checks."""
    _check_common(b1, b2, eps, weight_rule)
    if eps_root is not None:
        _check("eps_root", eps_root, lambda v: v >= 0.0 and math.isfinite(v), "finite and >= 0")
    k0, decay = _dof_args(k_dof, k_init, dof_decay, adaptive)
    return _t_momentum_transform(rule, b1, eps, k0, decay, mu_dtype, weight_rule,
                                 (TMomentumState, AtMomentumState))


def _bias_corrected(mu, nu, b1, b2, count_inc):
    return (optax.tree.bias_correction(mu, b1, count_inc),
            optax.tree.bias_correction(nu, b2, count_inc))


def _sgd_rule(momentum, b2) -> _Rule:
    def finish(g, trace, old_trace, nu, count):
        # The squared deviations that D normalised: from the previous mean (1 - momentum) T.
        dev = jax.tree.map(lambda x, t: x - (1 - momentum) * t, g, old_trace)
        nu = optax.tree.update_moment_per_elem_norm(dev, nu, b2, 2)
        return trace, nu, optax.safe_increment(count)

    return _Rule(optax.tree.zeros_like, finish, trace_form=True)


def _adabelief_rule(b1, b2, eps, eps_root) -> _Rule:
    def finish(g, mu, old_mu, s, count):
        del old_mu
        s = optax.tree.update_moment_per_elem_norm(optax.tree.sub(g, mu), s, b2, 2)
        s = jax.tree.map(lambda v: v + eps_root, s)
        count_inc = optax.safe_increment(count)
        mu_hat, s_hat = _bias_corrected(mu, s, b1, b2, count_inc)
        return jax.tree.map(lambda m, v: m / (jnp.sqrt(v) + eps), mu_hat, s_hat), s, count_inc

    return _Rule(optax.tree.zeros_like, finish, eps_terms=(("eps", eps), ("eps_root", eps_root)))


def _yogi_rule(b1, b2, eps, eps_root, initial_accumulator_value) -> _Rule:
    _check("initial_accumulator_value", initial_accumulator_value,
           lambda v: v > 0.0 and math.isfinite(v), "finite and > 0")

    def finish(g, mu, old_mu, v, count):
        del old_mu
        v = jax.tree.map(lambda x, v: v - (1 - b2) * jnp.sign(v - x * x) * (x * x), g, v)
        count_inc = optax.safe_increment(count)
        mu_hat, v_hat = _bias_corrected(mu, v, b1, b2, count_inc)
        out = jax.tree.map(lambda m, v: m / (jnp.sqrt(v + eps_root) + eps), mu_hat, v_hat)
        return out, v, count_inc

    return _Rule(lambda p: optax.tree.full_like(p, initial_accumulator_value), finish,
                 eps_terms=(("eps", eps), ("eps_root", eps_root)))


def _radam_rule(b1, b2, eps, eps_root, threshold) -> _Rule:
    def finish(g, mu, old_mu, v, count):
        del old_mu
        v = optax.tree.update_moment_per_elem_norm(g, v, b2, 2)
        count_inc = optax.safe_increment(count)
        ro_inf = 2.0 / (1.0 - b2) - 1.0
        b2t = b2**count_inc
        ro = ro_inf - 2 * count_inc * b2t / (1 - b2t)
        mu_hat, v_hat = _bias_corrected(mu, v, b1, b2, count_inc)
        # Same expression as optax.scale_by_radam, so k = inf is bit-identical.
        r = jnp.sqrt((ro - 4.0) * (ro - 2.0) * ro_inf / ((ro_inf - 4.0) * (ro_inf - 2.0) * ro))
        rectified = jax.tree.map(
            lambda m, v: r.astype(m.dtype) * m / (jnp.sqrt(v + eps_root) + eps), mu_hat, v_hat)
        out = jax.tree.map(lambda t, f: jnp.where(ro >= threshold, t, f), rectified, mu_hat)
        return out, v, count_inc

    return _Rule(optax.tree.zeros_like, finish, eps_terms=(("eps", eps), ("eps_root", eps_root)))


def scale_by_t_sgd(momentum: Numeric = 0.9, b2: Numeric = 0.999, eps: Numeric = 1e-8,
                   k_dof: Numeric = 1.0, accumulator_dtype: Any | None = None, *,
                   weight_rule: WeightRule = "iros2021") -> optax.GradientTransformation:
    r"""The momentum trace of SGD with a Student-t weighted average (fixed dof factor).

    :math:`T \leftarrow \beta T + \frac{1-\beta}{1-\mu} g` with the t-momentum coefficient
    :math:`\beta` (module docstring); ``k_dof=inf`` gives ``optax.trace(momentum)`` exactly.

    Args:
        momentum: :math:`\mu` of ``optax.trace``, the t-momentum's :math:`\beta_1`, in (0, 1).
        b2: decay of the EMA of squared deviations :math:`(g - m)^2` that :math:`D` uses.
        eps: added to that variance in :math:`D`.
        k_dof: dof factor :math:`k > 0` (inf allowed).
        accumulator_dtype: dtype of the trace, as in ``optax.trace``.

    Returns:
        An ``optax.GradientTransformation`` with state :class:`TMomentumState`.
    """
    return _transform(_sgd_rule(momentum, b2), momentum, b2, eps, k_dof, None, None, weight_rule,
                      False, accumulator_dtype)


def scale_by_at_sgd(momentum: Numeric = 0.9, b2: Numeric = 0.999,
                    eps: Numeric = 1e-8, k_init: Numeric = 1.0,
                    dof_decay: Numeric = 0.999, accumulator_dtype: Any | None = None, *,
                    weight_rule: WeightRule = "iros2021") -> optax.GradientTransformation:
    """:func:`scale_by_t_sgd` with the dof factor estimated online (``k_init``, ``dof_decay`` as
    in :func:`atmom.scale_by_at_adam`); state :class:`AtMomentumState`."""
    return _transform(_sgd_rule(momentum, b2), momentum, b2, eps, None, k_init, dof_decay,
                      weight_rule, True, accumulator_dtype)


def scale_by_t_adabelief(b1: Numeric = 0.9, b2: Numeric = 0.999, eps: Numeric = 1e-16,
                         eps_root: Numeric = 1e-16, k_dof: Numeric = 1.0, *,
                         weight_rule: WeightRule = "iros2021") -> optax.GradientTransformation:
    r"""AdaBelief with a Student-t weighted first moment of fixed dof factor ``k_dof`` (> 0, inf
    allowed); :math:`D` uses AdaBelief's previous :math:`s` (the EMA of :math:`(g - m)^2`). The
    other arguments and the defaults are ``optax.scale_by_belief``'s; ``k_dof=inf`` is it exactly.
    """
    return _transform(_adabelief_rule(b1, b2, eps, eps_root), b1, b2, eps, k_dof, None, None,
                      weight_rule, False, eps_root=eps_root)


def scale_by_at_adabelief(b1: Numeric = 0.9, b2: Numeric = 0.999,
                          eps: Numeric = 1e-16, eps_root: Numeric = 1e-16,
                          k_init: Numeric = 1.0, dof_decay: Numeric = 0.999, *,
                          weight_rule: WeightRule = "iros2021") -> optax.GradientTransformation:
    """:func:`scale_by_t_adabelief` with the dof factor estimated online."""
    return _transform(_adabelief_rule(b1, b2, eps, eps_root), b1, b2, eps, None, k_init,
                      dof_decay, weight_rule, True, eps_root=eps_root)


def scale_by_t_yogi(b1: Numeric = 0.9, b2: Numeric = 0.999, eps: Numeric = 1e-3,
                    eps_root: Numeric = 0.0, initial_accumulator_value: Numeric = 1e-6,
                    k_dof: Numeric = 1.0, *,
                    weight_rule: WeightRule = "iros2021") -> optax.GradientTransformation:
    r"""Yogi with a Student-t weighted first moment of fixed dof factor ``k_dof`` (> 0, inf
    allowed); :math:`D` uses Yogi's previous :math:`v`. The other arguments and the defaults are
    ``optax.scale_by_yogi``'s, and ``k_dof=inf`` is that transformation exactly."""
    rule = _yogi_rule(b1, b2, eps, eps_root, initial_accumulator_value)
    return _transform(rule, b1, b2, eps, k_dof, None, None, weight_rule, False, eps_root=eps_root)


def scale_by_at_yogi(b1: Numeric = 0.9, b2: Numeric = 0.999, eps: Numeric = 1e-3,
                     eps_root: Numeric = 0.0, initial_accumulator_value: Numeric = 1e-6,
                     k_init: Numeric = 1.0, dof_decay: Numeric = 0.999, *,
                     weight_rule: WeightRule = "iros2021") -> optax.GradientTransformation:
    """:func:`scale_by_t_yogi` with the dof factor estimated online."""
    rule = _yogi_rule(b1, b2, eps, eps_root, initial_accumulator_value)
    return _transform(rule, b1, b2, eps, None, k_init, dof_decay, weight_rule, True,
                      eps_root=eps_root)


def scale_by_t_radam(b1: Numeric = 0.9, b2: Numeric = 0.999, eps: Numeric = 1e-8,
                     eps_root: Numeric = 0.0, threshold: Numeric = 5.0, k_dof: Numeric = 1.0, *,
                     weight_rule: WeightRule = "iros2021") -> optax.GradientTransformation:
    r"""RAdam with a Student-t weighted first moment of fixed dof factor ``k_dof`` (> 0, inf
    allowed); :math:`D` uses Adam's previous :math:`v`. The other arguments and the defaults are
    ``optax.scale_by_radam``'s, and ``k_dof=inf`` is that transformation exactly."""
    return _transform(_radam_rule(b1, b2, eps, eps_root, threshold), b1, b2, eps, k_dof, None,
                      None, weight_rule, False, eps_root=eps_root)


def scale_by_at_radam(b1: Numeric = 0.9, b2: Numeric = 0.999, eps: Numeric = 1e-8,
                      eps_root: Numeric = 0.0, threshold: Numeric = 5.0, k_init: Numeric = 1.0,
                      dof_decay: Numeric = 0.999, *,
                      weight_rule: WeightRule = "iros2021") -> optax.GradientTransformation:
    """:func:`scale_by_t_radam` with the dof factor estimated online."""
    return _transform(_radam_rule(b1, b2, eps, eps_root, threshold), b1, b2, eps, None, k_init,
                      dof_decay, weight_rule, True, eps_root=eps_root)


def t_sgd(learning_rate: ScalarOrSchedule, momentum: Numeric = 0.9, b2: Numeric = 0.999,
          eps: Numeric = 1e-8, k_dof: Numeric = 1.0, accumulator_dtype: Any | None = None, *,
          weight_rule: WeightRule = "iros2021") -> optax.GradientTransformationExtraArgs:
    """t-SGD: ``chain(scale_by_t_sgd(...), scale_by_learning_rate(lr))``; with ``k_dof=inf``
    exactly ``optax.sgd(lr, momentum)``.

    Examples:
        >>> import jax.numpy as jnp, atmom
        >>> tx = atmom.t_sgd(1e-2, momentum=0.9)
        >>> state = tx.init({"w": jnp.ones(3)})
    """
    return _with_lr(scale_by_t_sgd(momentum, b2, eps, k_dof, accumulator_dtype,
                                   weight_rule=weight_rule), learning_rate)


def at_sgd(learning_rate: ScalarOrSchedule, momentum: Numeric = 0.9, b2: Numeric = 0.999,
           eps: Numeric = 1e-8, k_init: Numeric = 1.0, dof_decay: Numeric = 0.999,
           accumulator_dtype: Any | None = None, *,
           weight_rule: WeightRule = "iros2021") -> optax.GradientTransformationExtraArgs:
    """At-SGD: ``chain(scale_by_at_sgd(...), scale_by_learning_rate(lr))``."""
    return _with_lr(scale_by_at_sgd(momentum, b2, eps, k_init, dof_decay, accumulator_dtype,
                                    weight_rule=weight_rule), learning_rate)


def t_adabelief(learning_rate: ScalarOrSchedule, b1: Numeric = 0.9, b2: Numeric = 0.999,
                eps: Numeric = 1e-16, eps_root: Numeric = 1e-16, k_dof: Numeric = 1.0, *,
                weight_rule: WeightRule = "iros2021") -> optax.GradientTransformationExtraArgs:
    """t-AdaBelief; with ``k_dof=inf`` exactly ``optax.adabelief``."""
    return _with_lr(scale_by_t_adabelief(b1, b2, eps, eps_root, k_dof, weight_rule=weight_rule),
                    learning_rate)


def at_adabelief(learning_rate: ScalarOrSchedule, b1: Numeric = 0.9, b2: Numeric = 0.999,
                 eps: Numeric = 1e-16, eps_root: Numeric = 1e-16, k_init: Numeric = 1.0,
                 dof_decay: Numeric = 0.999, *,
                 weight_rule: WeightRule = "iros2021") -> optax.GradientTransformationExtraArgs:
    """At-AdaBelief: AdaBelief with an online-estimated t-momentum."""
    return _with_lr(scale_by_at_adabelief(b1, b2, eps, eps_root, k_init, dof_decay,
                                          weight_rule=weight_rule), learning_rate)


def t_yogi(learning_rate: ScalarOrSchedule, b1: Numeric = 0.9, b2: Numeric = 0.999,
           eps: Numeric = 1e-3, k_dof: Numeric = 1.0, *,
           weight_rule: WeightRule = "iros2021") -> optax.GradientTransformationExtraArgs:
    """t-Yogi; with ``k_dof=inf`` exactly ``optax.yogi`` (which fixes ``eps_root=0`` and
    ``initial_accumulator_value=1e-6``; use :func:`scale_by_t_yogi` to change them)."""
    return _with_lr(scale_by_t_yogi(b1, b2, eps, k_dof=k_dof, weight_rule=weight_rule),
                    learning_rate)


def at_yogi(learning_rate: ScalarOrSchedule, b1: Numeric = 0.9, b2: Numeric = 0.999,
            eps: Numeric = 1e-3, k_init: Numeric = 1.0, dof_decay: Numeric = 0.999, *,
            weight_rule: WeightRule = "iros2021") -> optax.GradientTransformationExtraArgs:
    """At-Yogi: Yogi with an online-estimated t-momentum."""
    return _with_lr(scale_by_at_yogi(b1, b2, eps, k_init=k_init, dof_decay=dof_decay,
                                     weight_rule=weight_rule), learning_rate)


def t_radam(learning_rate: ScalarOrSchedule, b1: Numeric = 0.9, b2: Numeric = 0.999,
            eps: Numeric = 1e-8, eps_root: Numeric = 0.0, threshold: Numeric = 5.0,
            k_dof: Numeric = 1.0, *,
            weight_rule: WeightRule = "iros2021") -> optax.GradientTransformationExtraArgs:
    """t-RAdam; with ``k_dof=inf`` exactly ``optax.radam``."""
    return _with_lr(scale_by_t_radam(b1, b2, eps, eps_root, threshold, k_dof,
                                     weight_rule=weight_rule), learning_rate)


def at_radam(learning_rate: ScalarOrSchedule, b1: Numeric = 0.9, b2: Numeric = 0.999,
             eps: Numeric = 1e-8, eps_root: Numeric = 0.0, threshold: Numeric = 5.0,
             k_init: Numeric = 1.0, dof_decay: Numeric = 0.999, *,
             weight_rule: WeightRule = "iros2021") -> optax.GradientTransformationExtraArgs:
    """At-RAdam: RAdam with an online-estimated t-momentum."""
    return _with_lr(scale_by_at_radam(b1, b2, eps, eps_root, threshold, k_init, dof_decay,
                                      weight_rule=weight_rule), learning_rate)
