r"""Per-example t-momentum: a Student-t weight for every example of a batch, one Adam step.

At-Adam (:mod:`atmom.optim.optimizers`) weights the stream of *batch-mean* gradients; when most
batches hold a few outlying examples that stream has no outliers left to reject. The transforms
here take per-example gradients instead (every leaf with a leading batch axis :math:`B`, e.g. from
``jax.vmap(jax.grad(loss), in_axes=(None, 0, 0))``, as ``optax.contrib.differentially_private_
aggregate`` does) and return updates without that axis. Per leaf of size :math:`d`, with
examples :math:`g_1 \dots g_B`, the previous first moment :math:`m`, Adam's second moment
:math:`v` and the per-example second moment :math:`s` (all not bias corrected):

.. math::

    D_b &= \sum_j (g_{bj} - m_j)^2 / (s_j + \epsilon)
        && \text{(Eq. tadam\_mahalan\_dist, } \sigma^2 = s) \\
    z_b &= \log(D_b + \epsilon), \quad \bar z_B = \tfrac1B \textstyle\sum_b z_b, \quad
        V_B = \tfrac1B \textstyle\sum_b (z_b - \bar z_B)^2 \\
    \tilde z &\leftarrow \lambda \tilde z + (1-\lambda) V_B
        + \lambda(1-\lambda)(\bar z_B - \bar z)^2, \quad
        \bar z \leftarrow \lambda \bar z + (1-\lambda) \bar z_B
        && \text{(lines 4-5, the batch as one group)} \\
    b &= \max(\epsilon, \tilde z - \psi_1(d/2)), \quad k = (1 + \sqrt{1 + 4b}) / b, \quad \nu = k d
        && \text{(lines 6-7)} \\
    w_b &= (\nu + d) / (\nu + D_b), \quad \bar w = \tfrac1B \textstyle\sum_b w_b, \quad
        \bar g = \textstyle\sum_b w_b g_b / \sum_b w_b && \text{(line 8)} \\
    m &\leftarrow \frac{W}{W + \bar w} m + \frac{\bar w}{W + \bar w} \bar g, \quad
        W \leftarrow \beta_1 (W + \bar w), \quad W_0 = \frac{\beta_1}{1 - \beta_1}
        && \text{(lines 9-11)} \\
    v &\leftarrow \beta_2 v + (1-\beta_2) \bar g^2, \quad
        s \leftarrow \beta_2 s + (1-\beta_2) \tfrac1B \textstyle\sum_b g_b^2, \quad
        u = \frac{m / (1-\beta_1^t)}{\sqrt{v / (1-\beta_2^t)} + \epsilon}

Line numbers are those of Algorithm 1 of Ilboudo et al. (2021), equations those of its Section
III; :math:`\tilde z, \bar z` pool the batch as one group of weight :math:`1 - \lambda` (the pooled
variance of Chan, Golub & LeVeque 1983). At :math:`B = 1` this is At-Adam (t-Adam for a fixed
:math:`k`) to float rounding; with ``k_dof=inf``, Adam on the batch mean (the choices and guards:
``docs/optimizers.md``). A gradient without the batch axis fails at the first update with a
one-line ``ValueError``: every leaf must be shaped ``(B, *params_leaf.shape)``. Put the transform
first in a chain.

References:
    Ilboudo, Kobayashi, Sugimoto, IROS 2021 (At-momentum, Algorithm 1); Ilboudo et al., IEEE
    TNNLS 2020 (t-momentum); Aeschliman, Park, Kak, ECCV 2010 (the dof estimator); Kingma, Ba,
    ICLR 2015 (Adam); Chan, Golub, LeVeque, The American Statistician 37(3), 1983.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from atmom.optim import tmomentum
from atmom.optim._common import (
    ScalarOrSchedule,
    _check_common,
    _check_eps_dtype,
    _dof_args,
    _with_lr,
)
from atmom.optim.optimizers import adam_direction, adam_second_moment, t_momentum_states

_F32 = jnp.float32
_F32_TINY = float(np.finfo(np.float32).tiny)


class ScaleByPerExampleTAdamState(NamedTuple):
    """State of the per-example transforms: Adam's ``count, mu, nu``, the per-example second
    moment ``sigma2`` (:math:`s`, the metric of :math:`D`) and the float32 per-leaf vectors
    ``weight_sum, z_mean, z_var, k`` of :class:`atmom.optim.tmomentum.TMomentumStats` (``z_*``
    stay 0 for a fixed dof)."""

    count: jax.Array
    mu: optax.Updates
    nu: optax.Updates
    sigma2: optax.Updates
    weight_sum: jax.Array
    z_mean: jax.Array
    z_var: jax.Array
    k: jax.Array

    per_leaf_dof = True  # found by atmom.dof_factors / t_momentum_states


def _is_float(x: Any) -> bool:
    return jnp.issubdtype(x.dtype, jnp.inexact)


def _sizes(mu_leaves) -> np.ndarray:
    # d of each leaf, at least 1 so that the statistics of an empty leaf stay finite.
    return np.maximum(tmomentum.leaf_sizes(mu_leaves), 1.0)


def _batch_size(updates: Any, mu_leaves: list) -> int:
    """B, after checking that every gradient leaf is shaped ``(B, *params_leaf.shape)``."""
    batch = set()
    for (path, g), m in zip(jax.tree_util.tree_flatten_with_path(updates)[0], mu_leaves,
                            strict=True):
        if np.ndim(g) != np.ndim(m) + 1 or np.shape(g)[1:] != np.shape(m):
            raise ValueError(
                f"per-example t-Adam needs per-example gradients (a leading batch axis, e.g. "
                f"jax.vmap(jax.grad(loss))): the gradient{jax.tree_util.keystr(path)} has shape "
                f"{np.shape(g)} for params of shape {np.shape(m)}")
        batch.add(np.shape(g)[0])
    if len(batch) > 1 or 0 in batch:
        raise ValueError(f"per-example gradients need one batch size B >= 1, got {sorted(batch)}")
    return batch.pop() if batch else 1


def _distances(g_leaves, mu_leaves, s_leaves, eps, batch: int) -> jax.Array:
    """:math:`D_b` of every example and leaf, float32 ``[B, n_leaves]`` (0 for non-float)."""
    cols = []
    for g, m, s in zip(g_leaves, mu_leaves, s_leaves, strict=True):
        if not _is_float(g):
            cols.append(jnp.zeros((batch,), _F32))
            continue
        t = tmomentum.mahalanobis_terms(g, m[None], s[None], eps)
        cols.append(tmomentum.saturate(jnp.sum(t, axis=tuple(range(1, t.ndim)))))
    return jnp.stack(cols, axis=1) if cols else jnp.zeros((batch, 0), _F32)


def _pooled_aeschliman(z_mean, z_var, dist, sizes, decay, eps):
    """Lines 3-7 of Algorithm 1 with the batch's :math:`z_b` pooled as one group."""
    decay, eps = jnp.asarray(decay, _F32), jnp.asarray(eps, _F32)
    z = jnp.log(dist + eps)
    z_batch = jnp.mean(z, axis=0)
    spread = jnp.mean(jnp.square(z - z_batch), axis=0)
    dz = z_batch - z_mean
    new_var = decay * z_var + (1.0 - decay) * spread + decay * (1.0 - decay) * (dz * dz)
    new_mean = decay * z_mean + (1.0 - decay) * z_batch
    b = jnp.maximum(eps, new_var - jnp.asarray(tmomentum.trigamma_half(sizes), _F32))
    return new_mean, new_var, (1.0 + jnp.sqrt(1.0 + 4.0 * b)) / b


def _scale_by_per_example(b1, b2, eps, k0, dof_decay, mu_dtype) -> optax.GradientTransformation:
    adaptive = dof_decay is not None
    mu_dtype = None if mu_dtype is None else jax.dtypes.canonicalize_dtype(mu_dtype)

    def init_fn(params):
        _check_eps_dtype("eps", eps, params)
        stats = tmomentum.init_stats(_sizes(jax.tree.leaves(params)), b1, k0, adaptive=adaptive)
        zeros = optax.tree.zeros_like(params)
        return ScaleByPerExampleTAdamState(
            jnp.zeros([], jnp.int32), optax.tree.zeros_like(params, dtype=mu_dtype), zeros, zeros,
            *stats)

    def update_fn(updates, state, params=None):
        del params
        g_leaves, treedef = jax.tree.flatten(updates)
        mu_l, nu_l, s_l = (treedef.flatten_up_to(x) for x in (state.mu, state.nu, state.sigma2))
        batch = _batch_size(updates, mu_l)
        sizes = _sizes(mu_l)
        active = np.array([_is_float(g) and np.size(m) > 0
                           for g, m in zip(g_leaves, mu_l, strict=True)], bool)
        dist = _distances(g_leaves, mu_l, s_l, eps, batch)
        if adaptive:
            z_mean, z_var, k = _pooled_aeschliman(state.z_mean, state.z_var, dist, sizes,
                                                  dof_decay, eps)
        else:  # the hyperparameter, so that optax.inject_hyperparams can change it
            z_mean, z_var, k = state.z_mean, state.z_var, jnp.full_like(state.k, k0)
        w = tmomentum.student_t_weight(dist, k, sizes)
        total = jnp.sum(w, axis=0)
        share = jnp.where(total >= _F32_TINY, w / total, 1.0 / batch)
        beta, one_minus, weight_sum = tmomentum.momentum_coefficients(
            state.weight_sum, jnp.mean(w, axis=0), k, b1)
        count = optax.safe_increment(state.count)
        bc1, bc2 = 1 - b1**count, 1 - b2**count
        leaves = []  # (update, m, v, s) per leaf
        for i, (g, m, v, s) in enumerate(zip(g_leaves, mu_l, nu_l, s_l, strict=True)):
            if not active[i]:  # a zero update in the params' dtype: float0 takes no arithmetic
                leaves.append((jnp.zeros_like(v), m, v, s))
                continue
            # Sums over the batch as contractions: XLA's CPU reductions over the batch axis are
            # several times slower, and far slower under a vmap over seeds.
            g_bar = jnp.tensordot(share[:, i].astype(g.dtype), g, axes=1)
            g2 = jnp.tensordot(jnp.full((batch,), 1.0 / batch, g.dtype), g * g, axes=1)
            m = tmomentum.mix_moment(g_bar, m, beta[i], one_minus[i])
            v = adam_second_moment(g_bar, v, b2)
            s = jnp.minimum((1 - b2) * g2 + b2 * s, jnp.finfo(s.dtype).max)
            leaves.append((adam_direction(m, v, bc1, bc2, eps),
                           m if mu_dtype is None else m.astype(mu_dtype), v, s))
        out, mu, nu, s2 = (treedef.unflatten([x[j] for x in leaves]) for j in range(4))

        keep = lambda new, old: jnp.where(active, new, old)  # inactive leaves keep their stats
        return out, ScaleByPerExampleTAdamState(
            count, mu, nu, s2, keep(weight_sum, state.weight_sum), keep(z_mean, state.z_mean),
            keep(z_var, state.z_var), keep(k, state.k))

    return optax.GradientTransformation(init_fn, update_fn)


def scale_by_per_example_t_adam(b1: Any = 0.9, b2: Any = 0.999, eps: Any = 1e-8, k_dof: Any = 1.0,
                                mu_dtype: Any | None = None) -> optax.GradientTransformation:
    """Per-example t-Adam (module docstring) with the fixed dof factor ``k_dof`` (``inf``: Adam
    on the batch mean). Arguments as :func:`atmom.scale_by_t_adam`; state
    :class:`ScaleByPerExampleTAdamState`."""
    _check_common(b1, b2, eps, "iros2021")
    return _scale_by_per_example(b1, b2, eps, _dof_args(k_dof, None, None, False)[0], None,
                                 mu_dtype)


def scale_by_per_example_at_adam(b1: Any = 0.9, b2: Any = 0.999, eps: Any = 1e-8,
                                 k_init: Any = 1.0, dof_decay: Any = 0.999,
                                 mu_dtype: Any | None = None) -> optax.GradientTransformation:
    """Per-example At-Adam (module docstring): the dof factor estimated online from the
    per-example log-distances. Arguments as :func:`atmom.scale_by_at_adam`."""
    _check_common(b1, b2, eps, "iros2021")
    k0, decay = _dof_args(None, k_init, dof_decay, True)
    return _scale_by_per_example(b1, b2, eps, k0, decay, mu_dtype)


def per_example_t_adam(learning_rate: ScalarOrSchedule, b1: Any = 0.9, b2: Any = 0.999,
                       eps: Any = 1e-8, k_dof: Any = 1.0, mu_dtype: Any | None = None
                       ) -> optax.GradientTransformationExtraArgs:
    """``chain(scale_by_per_example_t_adam(...), scale_by_learning_rate(learning_rate))``."""
    return _with_lr(scale_by_per_example_t_adam(b1, b2, eps, k_dof, mu_dtype), learning_rate)


def per_example_at_adam(learning_rate: ScalarOrSchedule, b1: Any = 0.9, b2: Any = 0.999,
                        eps: Any = 1e-8, k_init: Any = 1.0, dof_decay: Any = 0.999,
                        mu_dtype: Any | None = None) -> optax.GradientTransformationExtraArgs:
    """``chain(scale_by_per_example_at_adam(...), scale_by_learning_rate(learning_rate))``.

    Examples:
        >>> import jax, jax.numpy as jnp, atmom
        >>> params = {"w": jnp.zeros(3)}
        >>> xs = jnp.ones((32, 3)).at[0].set(100.0)  # 32 examples, one far off
        >>> loss = lambda p, x: jnp.sum((p["w"] - x) ** 2)
        >>> grads = jax.vmap(jax.grad(loss), in_axes=(None, 0))(params, xs)
        >>> tx = atmom.per_example_at_adam(1e-3)
        >>> state = tx.init(params)
        >>> updates, new_state = tx.update(grads, state)
        >>> updates["w"].shape
        (3,)
        >>> atmom.per_example_weights(grads, state, new_state).shape  # [B, n_leaves]
        (32, 1)
    """
    return _with_lr(scale_by_per_example_at_adam(b1, b2, eps, k_init, dof_decay, mu_dtype),
                    learning_rate)


def per_example_weights(grads: Any, state: optax.OptState, new_state: optax.OptState, *,
                        eps: Any = 1e-8) -> jax.Array:
    """The weights :math:`w_b` (float32 ``[B, n_leaves]``) that a per-example step gave
    ``grads``, recomputed for diagnostics from the state before the step (:math:`m, s`), the one
    after (:math:`k`) and the optimizer's ``eps``."""
    found = []
    for name, st in (("state", state), ("new_state", new_state)):
        inner = [x for x in t_momentum_states(st) if isinstance(x, ScaleByPerExampleTAdamState)]
        if len(inner) != 1:
            raise ValueError(f"{name} holds {len(inner)} per-example t-Adam states, need 1")
        found.append(inner[0])
    g_leaves, treedef = jax.tree.flatten(grads)
    mu_l, s_l = treedef.flatten_up_to(found[0].mu), treedef.flatten_up_to(found[0].sigma2)
    dist = _distances(g_leaves, mu_l, s_l, eps, _batch_size(grads, mu_l))
    return tmomentum.student_t_weight(dist, found[1].k, _sizes(mu_l))
