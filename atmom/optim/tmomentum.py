r"""The t-momentum core: a Student-t weighted first moment with an optional online dof estimate.

It knows nothing of Adam: :mod:`atmom.optim.optimizers` and :mod:`atmom.optim.family` combine it
with each base method's second moment. Per parameter tensor (leaf) of size :math:`d` it keeps a
scalar weight sum :math:`W` and, for the adaptive variant, two scalar statistics
:math:`\bar z, \tilde z` of the log Mahalanobis distance. One step, given the gradient :math:`g`,
the previous first moment :math:`m` and a previous variance estimate :math:`\sigma^2` (Adam's
:math:`v`, not bias corrected), is, as in Ilboudo et al. (2021), Eqs. (tadam_m)-(tadam_mahalan_dist)
and (tadam_modW):

.. math::

    D &= \sum_{j=1}^{d} \frac{(g_j - m_j)^2}{\sigma^2_j + \epsilon} \\
    w &= \frac{\nu + d}{\nu + D}, \qquad \nu = k d \\
    m &\leftarrow \frac{W}{W + w} m + \frac{w}{W + w} g \\
    W &\leftarrow \beta_1 (W + w), \qquad W_0 = \frac{\beta_1}{1 - \beta_1}

For :math:`\nu \to \infty`, :math:`w = 1` and :math:`W/(W+w) = \beta_1`: Adam's first moment.

The adaptive variant (At-momentum) re-estimates :math:`k` every step with Aeschliman's estimator
on :math:`z = \log(D + \epsilon)`, Eqs. (ema_z_var)-(ema_z_mean) of the 2021 paper:

.. math::

    \tilde z &\leftarrow \lambda \tilde z + \lambda (1 - \lambda)(z - \bar z)^2
        \quad\text{(with the previous } \bar z\text{)} \\
    \bar z &\leftarrow \lambda \bar z + (1 - \lambda) z \\
    b &= \max\left(\epsilon, \tilde z - \psi_1(d / 2)\right) \\
    k &= \frac{1 + \sqrt{1 + 4 b}}{b}

in the order of Algorithm 1 (lines 2-11): :math:`D`, :math:`\tilde z` then :math:`\bar z`,
:math:`k`, then *this* step's gradient weighted with the *new* :math:`\nu = k d`. As the authors'
code does, :math:`\bar z_0 = 0` and :math:`\tilde z_0 = 2(k_0 + 2)/k_0^2 + \psi_1(d/2)`, so the
estimate before any data is exactly :math:`k_0` (the transient that follows:
``docs/optimizers.md``).

``weight_rule`` picks the :math:`W` recursion: ``"iros2021"`` (default), :math:`W \leftarrow
\beta_1 (W + w)`, Eq. (tadam_modW) and line 11 of Algorithm 1, which the 2021 paper adopts from
Kobayashi et al. (2021, t-soft update), as the authors' PyTorch ``tmomentum`` 1.0.1 does; or
``"tnnls2020"``, :math:`W \leftarrow (2\beta_1 - 1)/\beta_1 \, W + w`, the original rule of the
TNNLS 2020 paper (Eq. (tadam_W) of the 2021 paper; needs :math:`\beta_1 > 1/2`). Both keep
:math:`W = \beta_1/(1-\beta_1)` when :math:`w \equiv 1` and differ after an outlier.

Per-leaf statistics are float32 vectors with one entry per leaf (``jax.tree.leaves`` order): one
small array to update, which ``optax.tree.map_params`` and sharding specs leave alone. For finite
inputs every statistic stays finite (:math:`D` saturates at the largest float32, :math:`W` is
floored at the smallest normal one); a NaN gradient propagates into the state, as in
``optax.adam`` (wrap the optimizer in ``optax.apply_if_finite`` to skip such steps).

References:
    Ilboudo, Kobayashi, Sugimoto, "Robust stochastic gradient descent with Student-t distribution
    based first-order momentum", IEEE TNNLS 2020 (t-momentum).
    Ilboudo, Kobayashi, Sugimoto, "Adaptive t-momentum-based optimization for unknown ratio of
    outliers in amateur data in imitation learning", IROS 2021 (At-momentum, Algorithm 1).
    Kobayashi, Ilboudo, "t-soft update of target network for deep reinforcement learning",
    Neural Networks 2021 (the decayed weight sum).
    Aeschliman, Park, Kak, "A novel parameter estimation algorithm for the multivariate
    t-distribution and its application to computer vision", ECCV 2010.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.special

# Which equations this module implements (Algorithm 1 of the IROS 2021 paper), recorded with
# checkpoints and results.
MATHS = "iros2021-alg1"

WeightRule = Literal["iros2021", "tnnls2020"]
WEIGHT_RULES = ("iros2021", "tnnls2020")
# Names of earlier releases, refused with a pointer to the new ones.
_RENAMED_RULES = {"paper": "tnnls2020", "tmomentum": "iros2021"}
Reduction = Literal["auto", "per_leaf", "fused"]
REDUCTIONS = ("auto", "per_leaf", "fused")

# From this many leaves on, "auto" computes D with one fused reduction; below it small models
# (the 22-leaf policy MLP) keep their per-leaf sums bit for bit.
FUSED_MIN_LEAVES = 64
# Row width of the fused reduction (padding costs at most chunk - 1 zeros per leaf).
FUSED_CHUNK = 1024
# Leaves per concatenation (3 inputs each): GPU fusions take about a hundred operands at most.
FUSED_GROUP = 16
# Width of the later levels that add up each leaf's row sums (a handful of tiny gathers).
_SEGMENT_WIDTH = 32

_F32 = jnp.float32
_F32_MAX = float(np.finfo(np.float32).max)
_F32_TINY = float(np.finfo(np.float32).tiny)


class TMomentumStats(NamedTuple):
    """Per-leaf t-momentum statistics, each a float32 vector with one entry per leaf: ``weight_sum``
    :math:`W`, ``z_mean`` :math:`\\bar z` and ``z_var`` :math:`\\tilde z`, the running mean and
    variance of :math:`\\log(D + \\epsilon)` (adaptive only; 0 for a fixed dof), and ``k``, the dof
    factor (:math:`\\nu = k d`; ``inf`` gives Adam's momentum)."""

    weight_sum: jax.Array
    z_mean: jax.Array
    z_var: jax.Array
    k: jax.Array


class TMomentumOutput(NamedTuple):
    """One t-momentum step: the new first moments (one array per leaf, in the old ones' dtype),
    the new :class:`TMomentumStats`, and :math:`D` and :math:`w` per leaf (float32 vectors)."""

    mu: list[jax.Array]
    stats: TMomentumStats
    mahalanobis: jax.Array
    weight: jax.Array


def leaf_sizes(leaves: Sequence[jax.typing.ArrayLike]) -> np.ndarray:
    """Sizes :math:`d` of the leaves as a float64 NumPy vector (static, known at trace time)."""
    return np.asarray([int(np.prod(np.shape(x))) for x in leaves], dtype=np.float64)


def trigamma_half(sizes: np.ndarray) -> np.ndarray:
    """:math:`\\psi_1(d/2)` per leaf, computed once in float64 at trace time."""
    return scipy.special.polygamma(1, np.asarray(sizes, dtype=np.float64) / 2.0)


def initial_z_var(k_init: jax.typing.ArrayLike, sizes: np.ndarray) -> jax.Array:
    """:math:`\\tilde z_0 = 2(k_0+2)/k_0^2 + \\psi_1(d/2)`, so that the first k is :math:`k_0`."""
    k0 = jnp.asarray(k_init, _F32)
    return (2.0 * (k0 + 2.0) / (k0 * k0) + jnp.asarray(trigamma_half(sizes), _F32)).astype(_F32)


def init_stats(sizes: np.ndarray, b1: jax.typing.ArrayLike, k: jax.typing.ArrayLike, *,
               adaptive: bool) -> TMomentumStats:
    """Initial statistics for leaves of ``sizes`` (:func:`leaf_sizes`): :math:`W_0 =
    \\beta_1/(1-\\beta_1)`, ``k`` the fixed dof factor or (``adaptive``) the initial one
    :math:`k_0`, with :math:`\\bar z, \\tilde z` initialised for Aeschliman's estimator."""
    n = len(sizes)
    # Divide before casting so a Python b1 = 0.9 gives W0 = 9 exactly, as in float64.
    weight_sum = jnp.full((n,), b1 / (1 - b1), _F32)
    k_vec = jnp.full((n,), k, _F32)
    z_mean = jnp.zeros((n,), _F32)
    # psi_1(0) is inf: an empty leaf's statistics are never updated, and d = 1 keeps them finite.
    z_var = (initial_z_var(k, np.maximum(sizes, 1)) if adaptive else jnp.zeros((n,), _F32))
    return TMomentumStats(weight_sum=weight_sum, z_mean=z_mean, z_var=z_var, k=k_vec)


def saturate(x: jax.Array) -> jax.Array:
    """``x`` capped at the largest float32, where :math:`D` saturates instead of overflowing to
    infinity (NaN stays NaN)."""
    return jnp.minimum(x, _F32_MAX)


def mahalanobis_terms(g: jax.Array, m: jax.Array, sigma2: jax.Array,
                      eps: jax.typing.ArrayLike) -> jax.Array:
    """The elementwise terms :math:`(g_j - m_j)^2 / (\\sigma^2_j + \\epsilon)` of :math:`D`, in
    float32 whatever the leaves' dtype."""
    diff = g.astype(_F32) - m.astype(_F32)
    return diff * diff / (sigma2.astype(_F32) + jnp.asarray(eps, _F32))


def mahalanobis_sq(g: jax.Array, m: jax.Array, sigma2: jax.Array,
                   eps: jax.typing.ArrayLike) -> jax.Array:
    """:math:`D = \\sum_j (g_j - m_j)^2 / (\\sigma^2_j + \\epsilon)` in float32, saturating at the
    largest float32 instead of overflowing to infinity (NaN inputs still give NaN)."""
    return saturate(jnp.sum(mahalanobis_terms(g, m, sigma2, eps)))


def _rows_per_leaf(sizes: np.ndarray, chunk: int) -> np.ndarray:
    # At least one (zero) row per leaf, so that an empty leaf still owns a D (of 0).
    return np.maximum(1, -(-sizes.astype(np.int64) // chunk))


def _segment_plan(counts: np.ndarray, width_cap: int) -> list[np.ndarray]:
    """Static gather indices, one ``[rows, width]`` int32 array per level, that sum ``counts[i]``
    consecutive entries per segment: each level pads every segment to a multiple of ``width``
    (pointing at an appended zero) and sums rows of ``width``, until each segment is one entry."""
    plan = []
    counts = np.asarray(counts, np.int64)
    while counts.max() > 1:
        width = int(min(width_cap, 1 << int(counts.max() - 1).bit_length()))
        rows = -(-counts // width)
        pad_index = int(counts.sum())
        idx = np.full((int(rows.sum()), width), pad_index, np.int64)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        row_starts = np.concatenate([[0], np.cumsum(rows)[:-1]])
        flat = idx.reshape(-1)
        for start, count, row0 in zip(starts, counts, row_starts, strict=True):
            flat[row0 * width : row0 * width + count] = np.arange(start, start + count)
        plan.append(idx.astype(np.int32))
        counts = rows
    return plan


def fused_mahalanobis_sq(grads: Sequence[jax.Array], mu: Sequence[jax.Array],
                         sigma2: Sequence[jax.Array], eps: jax.typing.ArrayLike, *,
                         chunk: int = FUSED_CHUNK, group: int = FUSED_GROUP) -> jax.Array:
    """:math:`D` of every leaf (float32 vector) from about ``n / group`` reductions instead of
    the ``n`` of :func:`mahalanobis_sq` (launch-bound on a GPU at hundreds of leaves).

    Each leaf's terms (:func:`mahalanobis_terms`) are zero-padded to a multiple of ``chunk`` and
    concatenated, ``group`` leaves at a time, into ``[rows, chunk]`` arrays whose rows are summed;
    each leaf's row sums are then added up with static gathers, deterministic on GPUs (unlike a
    scatter-add's atomics). Saturation and NaN propagation are those of :func:`mahalanobis_sq`,
    the values the same to float32 rounding. Under ``jax.vmap`` the flattening stays within
    each example.
    """
    if chunk < 1 or group < 1:
        raise ValueError(f"chunk and group must be >= 1, got chunk={chunk}, group={group}")
    sizes = leaf_sizes(grads)
    if len(sizes) == 0:
        return jnp.zeros((0,), _F32)
    rows = _rows_per_leaf(sizes, chunk)
    padded = []
    for g, m, s, n_rows in zip(grads, mu, sigma2, rows, strict=True):
        t = mahalanobis_terms(g, m, s, eps).reshape(-1)
        padded.append(jnp.pad(t, (0, int(n_rows) * chunk - t.shape[0])))
    # One row reduction per group of leaves: few enough operands per concatenation that the
    # elementwise terms fuse into it instead of being written out.
    sums = jnp.concatenate([jnp.concatenate(padded[i : i + group]).reshape(-1, chunk).sum(axis=-1)
                            for i in range(0, len(padded), group)])
    for idx in _segment_plan(rows, _SEGMENT_WIDTH):
        sums = jnp.concatenate([sums, jnp.zeros((1,), _F32)])[idx].sum(axis=-1)
    return saturate(sums)


def leaf_mahalanobis_sq(grads: Sequence[jax.Array], mu: Sequence[jax.Array],
                        sigma2: Sequence[jax.Array], eps: jax.typing.ArrayLike,
                        reduction: Reduction = "auto") -> jax.Array:
    """:math:`D` per leaf as a float32 vector, by the ``reduction`` of :func:`t_momentum`."""
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
    if reduction == "auto":
        reduction = "fused" if len(grads) >= FUSED_MIN_LEAVES else "per_leaf"
    if reduction == "fused":
        return fused_mahalanobis_sq(grads, mu, sigma2, eps)
    if len(grads) == 0:
        return jnp.zeros((0,), _F32)
    return jnp.stack([mahalanobis_sq(g, m, s, eps)
                      for g, m, s in zip(grads, mu, sigma2, strict=True)])


def check_weight_rule(weight_rule: str) -> None:
    """Raise a one-line ``ValueError`` unless ``weight_rule`` is one of :data:`WEIGHT_RULES`."""
    if weight_rule in _RENAMED_RULES:
        raise ValueError(f"weight_rule={weight_rule!r} was renamed: use "
                         f"{_RENAMED_RULES[weight_rule]!r} (one of {WEIGHT_RULES}; see "
                         "atmom.optim.tmomentum)")
    if weight_rule not in WEIGHT_RULES:
        raise ValueError(f"weight_rule must be one of {WEIGHT_RULES}, got {weight_rule!r}")


def aeschliman_step(z_mean: jax.Array, z_var: jax.Array, mahalanobis: jax.Array,
                    trigamma: jax.typing.ArrayLike, decay: jax.typing.ArrayLike,
                    eps: jax.typing.ArrayLike) -> tuple[jax.Array, jax.Array, jax.Array]:
    r"""One step of Aeschliman's dof estimator on :math:`z = \log(D + \epsilon)`, elementwise.

    Lines 3-7 of Algorithm 1 (Ilboudo et al., 2021) with :math:`\nu = k d`:

    .. math::

        \tilde z \leftarrow \lambda \tilde z + \lambda(1-\lambda)(z - \bar z)^2, \quad
        \bar z \leftarrow \lambda \bar z + (1-\lambda) z, \quad
        b = \max(\epsilon, \tilde z - \psi_1(d/2)), \quad k = (1 + \sqrt{1 + 4b}) / b

    ``trigamma`` is :math:`\psi_1(d/2)` (:func:`trigamma_half`); every argument may be a scalar
    (one leaf) or a vector (all leaves). Returns the new ``(z_mean, z_var, k)``.
    """
    decay = jnp.asarray(decay, _F32)
    eps = jnp.asarray(eps, _F32)
    z = jnp.log(mahalanobis + eps)
    dz = z - z_mean
    new_var = decay * z_var + decay * (1.0 - decay) * (dz * dz)
    new_mean = decay * z_mean + (1.0 - decay) * z
    b = jnp.maximum(eps, new_var - jnp.asarray(trigamma, _F32))
    k = (1.0 + jnp.sqrt(1.0 + 4.0 * b)) / b
    return new_mean, new_var, k


def student_t_weight(mahalanobis: jax.Array, k: jax.Array, sizes: np.ndarray | float) -> jax.Array:
    """:math:`w = (\\nu + d)/(\\nu + D)` with :math:`\\nu = k d`; exactly 1 when :math:`\\nu` is
    infinite (``k = inf``, or so large that it overflows). ``sizes`` is :math:`d`, per leaf or a
    scalar."""
    d = jnp.asarray(sizes, _F32)
    nu = k * d
    finite_w = (nu + d) / (nu + mahalanobis)
    return jnp.where(jnp.isinf(nu), jnp.ones_like(finite_w), finite_w)


def momentum_coefficients(weight_sum: jax.Array, w: jax.Array, k: jax.Array,
                          b1: jax.typing.ArrayLike, weight_rule: WeightRule = "iros2021"
                          ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Mixing coefficients ``(beta, one_minus_beta, new_weight_sum)`` of the t-momentum,
    elementwise: the new moment is ``one_minus_beta * g + beta * m`` (lines 9-10 of Algorithm 1),
    the new weight sum follows ``weight_rule`` (line 11). Where ``k`` is infinite they are ``b1``
    and ``1 - b1`` as ``optax.scale_by_adam`` computes them (:math:`W` stays): Adam, bit for bit.
    """
    check_weight_rule(weight_rule)
    is_inf = jnp.isinf(k)
    total = weight_sum + w
    beta = jnp.where(is_inf, b1, weight_sum / total).astype(_F32)
    one_minus = jnp.where(is_inf, 1 - b1, w / total).astype(_F32)
    b1_32 = jnp.asarray(b1, _F32)
    if weight_rule == "tnnls2020":
        grown = (2.0 * b1_32 - 1.0) / b1_32 * weight_sum + w
    else:
        grown = b1_32 * total
    # W decays geometrically while every gradient is an extreme outlier (w underflows to 0);
    # flooring it keeps W / (W + w) well defined instead of 0 / 0.
    new_weight_sum = jnp.where(is_inf, weight_sum, jnp.maximum(grown, _F32_TINY))
    return beta, one_minus, new_weight_sum


def mix_moment(g: jax.Array, m: jax.Array, beta: jax.typing.ArrayLike,
               one_minus: jax.typing.ArrayLike) -> jax.Array:
    """The new first moment ``one_minus * g + beta * m`` (lines 9-10 of Algorithm 1) from the
    coefficients of :func:`momentum_coefficients`, elementwise, each product in the dtype of its
    leaf."""
    return (jnp.asarray(one_minus).astype(g.dtype) * g
            + jnp.asarray(beta).astype(m.dtype) * m)


def t_momentum(grads: Sequence[jax.Array], mu: Sequence[jax.Array], sigma2: Sequence[jax.Array],
               stats: TMomentumStats, *, b1: jax.typing.ArrayLike, eps: jax.typing.ArrayLike,
               dof_decay: jax.typing.ArrayLike | None = None, weight_rule: WeightRule = "iros2021",
               reduction: Reduction = "auto") -> TMomentumOutput:
    r"""One t-momentum step for a list of leaves (a :class:`TMomentumOutput`): the shared core of
    all t-momentum optimizers.

    Args:
        grads: the gradient leaves :math:`g`.
        mu: the previous first moments :math:`m` (any float dtype; the result keeps it).
        sigma2: the previous variance estimates :math:`\sigma^2` (e.g. Adam's :math:`v` before this
            step's update, not bias corrected).
        stats: the previous :class:`TMomentumStats`, one entry per leaf.
        b1: :math:`\beta_1`.
        eps: :math:`\epsilon` in :math:`D`, in :math:`\log(D+\epsilon)` and the floor of :math:`b`.
        dof_decay: :math:`\lambda` of Aeschliman's estimator; ``None`` keeps ``stats.k`` fixed
            (t-momentum), a value re-estimates it (At-momentum). The only static switch.
        weight_rule: ``"iros2021"`` (default) or ``"tnnls2020"`` (module docstring).
        reduction: how the per-leaf :math:`D` are summed: ``"per_leaf"`` (:func:`mahalanobis_sq`),
            ``"fused"`` (:func:`fused_mahalanobis_sq`) or ``"auto"`` (default: fused from
            :data:`FUSED_MIN_LEAVES` leaves on); the two agree to float32 rounding.
    """
    sizes = leaf_sizes(grads)
    check_weight_rule(weight_rule)
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
    if len(grads) == 0:
        empty = jnp.zeros((0,), _F32)
        return TMomentumOutput(mu=[], stats=stats, mahalanobis=empty, weight=empty)
    # D as one vector: the bookkeeping below is a few small vector ops whatever the leaf count.
    dist = leaf_mahalanobis_sq(grads, mu, sigma2, eps, reduction)
    if dof_decay is None:
        z_mean, z_var, k = stats.z_mean, stats.z_var, stats.k
    else:
        z_mean, z_var, k = aeschliman_step(stats.z_mean, stats.z_var, dist, trigamma_half(sizes),
                                           dof_decay, eps)
    w = student_t_weight(dist, k, sizes)
    beta, one_minus, weight_sum = momentum_coefficients(stats.weight_sum, w, k, b1, weight_rule)
    new_mu = [mix_moment(g, m, beta[i], one_minus[i])
              for i, (g, m) in enumerate(zip(grads, mu, strict=True))]
    new_stats = TMomentumStats(weight_sum=weight_sum, z_mean=z_mean, z_var=z_var, k=k)
    return TMomentumOutput(mu=new_mu, stats=new_stats, mahalanobis=dist, weight=w)
