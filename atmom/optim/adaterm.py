r"""AdaTerm: every moment of an Adam-like optimizer estimated under a Student-t model.

AdaTerm (Ilboudo et al., arXiv 2201.06714; Neurocomputing 2023) is the successor of t-momentum
by the same group. Where t-Adam weights only the first moment, AdaTerm models the gradient of each
parameter tensor (leaf, :math:`d` elements) as a diagonal Student-t with location :math:`m`, scale
:math:`\sigma^2 = v + s` and dof :math:`\nu`, and updates *all three* with the same robust weight;
:math:`\nu` gets its own online update. Per leaf, one step with gradient :math:`g` is

.. math::

    \delta &= (g - m)^2, \qquad \sigma^2 = v + s \\
    \bar D &= \frac{1}{d} \sum_j \frac{\delta_j}{\sigma^2_j}
        \quad\text{(the mean, not the sum, of the Mahalanobis terms)} \\
    w &= \frac{\nu + 1}{\nu + \bar D}, \qquad w_{max} = \frac{\nu + 1}{\nu}, \qquad
    \tau = \frac{w}{w_{max}} = \frac{\nu}{\nu + \bar D} \\
    \tau_1 &= \tau (1 - \beta_1), \qquad \tau_2 = \tau (1 - \beta_2) \\
    \Delta &= \max\!\left(\frac{\delta - \bar D \sigma^2}{\nu}, \epsilon^2\right) \\
    m &\leftarrow (1 - \tau_1) m + \tau_1 g \\
    v &\leftarrow (1 - \tau_2) v + \tau_2 \delta \\
    s &\leftarrow (1 - \tau_2) s + \tau_2 \Delta

and the dof moves towards a target with its own robust rate (:math:`\beta_\nu` = ``dof_decay``,
:math:`\underline k` = ``k_dof``, the smallest dof allowed, :math:`t_{min}` the smallest normal
float32):

.. math::

    w_\nu &= w - \log \max(w, t_{min}), \qquad
    w_\nu^{max} = \max\left(w_{max} - \log w_{max}, -\log t_{min}\right) \\
    \tau_\nu &= \frac{w_\nu}{w_\nu^{max}} (1 - \beta_\nu) \\
    \nu^\ast &= \frac{(\nu + 2)/(\nu + 1) + \nu}{w_\nu}
        \left(1 - \frac{\underline k}{\nu}\right) + \underline k + \epsilon \\
    \nu &\leftarrow (1 - \tau_\nu) \nu + \tau_\nu \nu^\ast

All right-hand sides use the previous :math:`m, v, s, \nu`. The update is

.. math::

    u = \frac{m / c_1}{\sqrt{(v + s) / c_2}}, \qquad
    c_1 = 1 - \beta_1^t,\ c_2 = 1 - \beta_2^t

or, with ``adaptive_bias_correction=True``, :math:`c_i \leftarrow (1 - \tau_i) c_i + \tau_i`
(:math:`c_i = 0` initially), which counts the weights actually applied. Initial values:
:math:`m = v = 0`, :math:`s = \epsilon^2`, :math:`\nu = \max(\underline k + \epsilon, \nu_0)`.

``k_dof=inf`` gives the limit :math:`\nu \to \infty` exactly, an AdaBelief-like Adam
(:math:`\tau = 1`, :math:`s \equiv \epsilon^2`). As :math:`\bar D` is a mean, :math:`\nu` compares
with t-Adam's dof *factor* :math:`k`: the state stores it in the field ``k``, which
:func:`atmom.dof_factors` reports.

The equations are transcribed from the authors' public PyTorch reference implementation of
AdaTerm, with its defaults (``b1=0.9, b2=0.9, eps=1e-5, k_dof=1, dof_decay=0.9``) and without its
``amsgrad`` and ``uncentered`` options; the tests check them against a float64 NumPy
transcription. Finite gradients keep the state finite (squared deviations, :math:`\bar D` and the
variances saturate at the largest float32); non-finite ones propagate, as in ``optax.adam``. The
per-leaf scalars (:math:`\nu, c_1, c_2`) are float32 vectors, one entry per leaf; elementwise
statistics are computed in float32 and stored in the parameters' dtype.

References:
    Ilboudo, Kobayashi, Sugimoto, "AdaTerm: Adaptive T-distribution estimated robust moments
    towards noise-robust stochastic gradient optimizer", arXiv 2201.06714 (2022); journal
    version "... for noise-robust stochastic gradient optimization", Neurocomputing (2023).
    Ilboudo, Kobayashi, Sugimoto, "Robust stochastic gradient descent with Student-t distribution
    based first-order momentum", IEEE TNNLS 2020.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from atmom.optim._common import (
    Numeric,
    ScalarOrSchedule,
    _check,
    _check_eps_dtype,
    _concrete,
    _live_leaves,
    _put,
    _take,
    _with_lr,
)

_F32 = jnp.float32
_F32_MAX = float(np.finfo(np.float32).max)
_F32_TINY = float(np.finfo(np.float32).tiny)
_NEG_LOG_TINY = -math.log(_F32_TINY)


class ScaleByAdaTermState(NamedTuple):
    """State of :func:`scale_by_adaterm`: ``count``; params-shaped ``mu`` (:math:`m`), ``nu``
    (:math:`v`) and ``floor`` (:math:`s`); float32 per-leaf vectors ``k`` (:math:`\\nu`) and
    ``bias1, bias2`` (:math:`c_1, c_2`, read with ``adaptive_bias_correction=True`` only)."""

    count: jax.Array
    mu: optax.Updates
    nu: optax.Updates
    floor: optax.Updates
    k: jax.Array
    bias1: jax.Array
    bias2: jax.Array

    # Lets atmom.dof_factors / t_momentum_states find this state (see atmom.optim.optimizers).
    per_leaf_dof = True


def _leaf_step(g, m, v, s, nu, b1, b2, eps, eps2):
    """The elementwise part for one leaf (float32); ``nu`` is that leaf's scalar dof."""
    g, m, v, s = g.astype(_F32), m.astype(_F32), v.astype(_F32), s.astype(_F32)
    diff = g - m
    delta = jnp.minimum(diff * diff, _F32_MAX)
    sigma2 = jnp.minimum(v + s, _F32_MAX)
    dbar = jnp.minimum(jnp.mean(delta / sigma2), _F32_MAX)
    inf_dof = jnp.isinf(nu)
    tau = jnp.where(inf_dof, 1.0, nu / (nu + dbar))
    floor_target = jnp.where(inf_dof, eps2, jnp.maximum((delta - dbar * sigma2) / nu, eps2))
    tau1, tau2 = tau * (1 - b1), tau * (1 - b2)
    new_m = (1 - tau1) * m + tau1 * g
    new_v = jnp.minimum((1 - tau2) * v + tau2 * delta, _F32_MAX)
    new_s = jnp.minimum((1 - tau2) * s + tau2 * floor_target, _F32_MAX)
    return new_m, new_v, new_s, dbar, tau1, tau2


def _dof_step(nu, dbar, k_min, eps, dof_decay):
    """New dof per leaf (vectors); ``nu = inf`` stays inf."""
    inf_dof = jnp.isinf(nu)
    safe = jnp.where(inf_dof, 1.0, nu)
    w = (safe + 1) / (safe + dbar)
    w_max = (safe + 1) / safe
    w_dof = w - jnp.log(jnp.maximum(w, _F32_TINY))
    # w - log w is largest for the smallest w, which cannot go below the smallest normal float.
    w_dof_max = jnp.maximum(w_max - jnp.log(w_max), _NEG_LOG_TINY)
    tau_dof = w_dof / w_dof_max * (1 - dof_decay)
    target = ((safe + 2) / (safe + 1) + safe) / w_dof * (1 - k_min / safe) + (k_min + eps)
    new = (1 - tau_dof) * safe + tau_dof * target
    return jnp.where(inf_dof, nu, new)


def _check_args(b1, b2, eps, k_dof, dof_decay, dof_init, adaptive_bias_correction) -> None:
    _check("b1", b1, lambda v: 0.0 <= v < 1.0, "in [0, 1)")
    _check("b2", b2, lambda v: 0.0 <= v < 1.0, "in [0, 1)")
    _check("eps", eps, lambda v: v > 0.0 and math.isfinite(v), "finite and > 0")
    _check("k_dof", k_dof, lambda v: v > 0.0, "> 0 (inf allowed)")
    _check("dof_decay", dof_decay, lambda v: 0.0 <= v <= 1.0, "in [0, 1]")
    _check("dof_init", dof_init, lambda v: 0.0 <= v < math.inf, "finite and >= 0")
    if not isinstance(adaptive_bias_correction, bool):
        raise ValueError("adaptive_bias_correction must be a bool, got "
                         f"{adaptive_bias_correction!r}")


def scale_by_adaterm(b1: Numeric = 0.9, b2: Numeric = 0.9,
                     eps: Numeric = 1e-5, k_dof: Numeric = 1.0,
                     dof_decay: Numeric = 0.9, dof_init: Numeric = 0.0, *,
                     adaptive_bias_correction: bool = False) -> optax.GradientTransformation:
    r"""Rescale updates by AdaTerm (equations in the module docstring).

    Args:
        b1: decay of the robust location, in [0, 1).
        b2: decay of the robust variance and floor, in [0, 1).
        eps: :math:`\epsilon`; :math:`\epsilon^2` is the initial and smallest floor :math:`s`.
        k_dof: :math:`\underline k > 0`, the smallest dof; ``inf`` fixes :math:`\nu = \infty`
            (no robust weighting).
        dof_decay: :math:`\beta_\nu \in [0, 1]`; 1 keeps the dof at its initial value.
        dof_init: :math:`\nu_0 \ge 0`; the initial dof is :math:`\max(\underline k + \epsilon,
            \nu_0)`.
        adaptive_bias_correction: count the applied weights in the bias corrections instead of
            :math:`1 - \beta^t` (static).

    Returns:
        An ``optax.GradientTransformation`` with state :class:`ScaleByAdaTermState`.
    """
    _check_args(b1, b2, eps, k_dof, dof_decay, dof_init, adaptive_bias_correction)

    def init_fn(params):
        # eps^2 is the floor s, stored in the params' dtype: 0 in float16 for the default eps.
        eps_value = _concrete(eps)
        if eps_value is not None:
            _check_eps_dtype("eps**2", eps_value * eps_value, params)
        n = len(jax.tree.leaves(params))
        eps2 = jnp.asarray(eps, _F32) ** 2
        floor = jax.tree.map(lambda p: jnp.full(p.shape, eps2, p.dtype), params)
        k0 = jnp.maximum(jnp.asarray(k_dof, _F32) + jnp.asarray(eps, _F32),
                         jnp.asarray(dof_init, _F32))
        zeros = jnp.zeros((n,), _F32)
        return ScaleByAdaTermState(jnp.zeros([], jnp.int32), optax.tree.zeros_like(params),
                                   optax.tree.zeros_like(params), floor, jnp.full((n,), k0, _F32),
                                   bias1=zeros, bias2=zeros)

    def update_fn(updates, state, params=None):
        del params
        g_all, treedef = jax.tree.flatten(updates)
        m_all, v_all, s_all = (treedef.flatten_up_to(x) for x in (state.mu, state.nu, state.floor))
        b1_, b2_, eps_ = jnp.asarray(b1, _F32), jnp.asarray(b2, _F32), jnp.asarray(eps, _F32)
        eps2 = eps_ * eps_
        count = optax.safe_increment(state.count)
        # Integer and empty leaves pass through (atmom.optim._common._live_leaves).
        live = _live_leaves(g_all)
        leaves = [_take(x, live) for x in (g_all, m_all, v_all, s_all)]
        if not leaves[0]:
            return jax.tree.map(jnp.zeros_like, updates), state._replace(count=count)
        k_old, bias1_old, bias2_old = (_take(x, live) for x in (state.k, state.bias1, state.bias2))
        steps = [_leaf_step(g, m, v, s, k_old[i], b1_, b2_, eps_, eps2)
                 for i, (g, m, v, s) in enumerate(zip(*leaves, strict=True))]
        dbar, tau1, tau2 = (jnp.stack([x[j] for x in steps]) for j in (3, 4, 5))
        k = _dof_step(k_old, dbar, jnp.asarray(k_dof, _F32), eps_, jnp.asarray(dof_decay, _F32))
        bias1, bias2 = (1 - tau1) * bias1_old + tau1, (1 - tau2) * bias2_old + tau2
        if adaptive_bias_correction:
            c1, c2 = bias1, bias2
        else:
            t = count.astype(_F32)
            c1 = jnp.broadcast_to(1 - b1_**t, bias1.shape)
            c2 = jnp.broadcast_to(1 - b2_**t, bias2.shape)
        # (update, m, v, s) per leaf, each in the dtype of its leaf (g, m, v, s).
        new = [((m / c1[i]) / jnp.sqrt((v + s) / c2[i]), m, v, s)
               for i, (m, v, s, *_) in enumerate(steps)]
        out, mus, vs, ss = ([x[j].astype(ref.dtype) for x, ref in zip(new, leaves[j], strict=True)]
                            for j in range(4))
        if live is not None:
            out = _put([jnp.zeros_like(x) for x in g_all], live, out)
            mus, vs, ss = _put(m_all, live, mus), _put(v_all, live, vs), _put(s_all, live, ss)
            k = _put(state.k, live, k)
            bias1, bias2 = _put(state.bias1, live, bias1), _put(state.bias2, live, bias2)
        unflat = lambda xs: jax.tree.unflatten(treedef, xs)
        return unflat(out), ScaleByAdaTermState(count, unflat(mus), unflat(vs), unflat(ss), k,
                                                bias1, bias2)

    return optax.GradientTransformation(init_fn, update_fn)


def adaterm(learning_rate: ScalarOrSchedule, b1: Numeric = 0.9, b2: Numeric = 0.9,
            eps: Numeric = 1e-5, k_dof: Numeric = 1.0, dof_decay: Numeric = 0.9,
            dof_init: Numeric = 0.0, *,
            adaptive_bias_correction: bool = False) -> optax.GradientTransformationExtraArgs:
    """AdaTerm: ``chain(scale_by_adaterm(...), scale_by_learning_rate(learning_rate))``.

    Examples:
        >>> import jax.numpy as jnp, atmom, optax
        >>> tx = atmom.optim.adaterm(1e-3)
        >>> params = {"w": jnp.ones(3)}
        >>> state = tx.init(params)
        >>> updates, state = tx.update({"w": jnp.ones(3)}, state)
        >>> params = optax.apply_updates(params, updates)
    """
    return _with_lr(scale_by_adaterm(b1, b2, eps, k_dof, dof_decay, dof_init,
                                     adaptive_bias_correction=adaptive_bias_correction),
                    learning_rate)


def adaterm_state(state: optax.OptState) -> ScaleByAdaTermState | None:
    """The (single) AdaTerm state inside any optimizer state, or None."""
    found = jax.tree.leaves(state, is_leaf=lambda x: isinstance(x, ScaleByAdaTermState))
    found = [x for x in found if isinstance(x, ScaleByAdaTermState)]
    if len(found) > 1:
        raise ValueError(f"state holds {len(found)} AdaTerm states")
    return found[0] if found else None
