r"""The t-momentum core: a Student-t weighted first moment with an optional online dof estimate.

This module holds the one piece of mathematics that every t-momentum optimizer shares. It knows
nothing of Adam: :mod:`atmom.optim.optimizers` combines it with a second moment to build t-Adam and
At-Adam, and a t-AdaBelief or t-Yogi would reuse it unchanged.

Per parameter tensor (leaf) of size :math:`d` the t-momentum keeps a scalar weight sum :math:`W`
and, for the adaptive variant, two scalar statistics :math:`\bar z, \tilde z` of the log
Mahalanobis distance. One step, given the gradient :math:`g`, the previous first moment :math:`m`
and a previous variance estimate :math:`\sigma^2` (Adam's :math:`v`, not bias corrected), is, as in
Ilboudo et al. (2021), Eqs. (tadam_m)-(tadam_mahalan_dist) and (tadam_modW):

.. math::

    D &= \sum_{j=1}^{d} \frac{(g_j - m_j)^2}{\sigma^2_j + \epsilon} \\
    w &= \frac{\nu + d}{\nu + D}, \qquad \nu = k d \\
    m &\leftarrow \frac{W}{W + w} m + \frac{w}{W + w} g \\
    W &\leftarrow \beta_1 (W + w), \qquad W_0 = \frac{\beta_1}{1 - \beta_1}

For :math:`\nu \to \infty` the weight is :math:`w = 1`, :math:`W` stays at its initial value and
:math:`W/(W+w) = \beta_1`: the update is exactly Adam's first moment.

The adaptive variant (At-momentum) re-estimates :math:`k` every step with Aeschliman's estimator of
the Student-t degrees of freedom applied to :math:`z = \log(D + \epsilon)`, with the exponential
moving mean and variance of Eqs. (ema_z_var)-(ema_z_mean) of the 2021 paper:

.. math::

    \tilde z &\leftarrow \lambda \tilde z + \lambda (1 - \lambda)(z - \bar z)^2
        \quad\text{(with the previous } \bar z\text{)} \\
    \bar z &\leftarrow \lambda \bar z + (1 - \lambda) z \\
    b &= \max\left(\epsilon, \tilde z - \psi_1(d / 2)\right) \\
    k &= \frac{1 + \sqrt{1 + 4 b}}{b}

The order is that of Algorithm 1 (its lines 2-11): compute :math:`D`, update :math:`\tilde z` then
:math:`\bar z`, compute :math:`k`, and weight *this* step's gradient with the *new*
:math:`\nu = k d`. The paper leaves the initial statistics open; as the authors' code does,
:math:`\bar z_0 = 0` and :math:`\tilde z_0 = 2(k_0 + 2)/k_0^2 + \psi_1(d/2)`, which makes the
estimate before any data exactly :math:`k_0`. With :math:`\bar z_0 = 0` far below the typical
:math:`z`, :math:`(z - \bar z)^2` is large until :math:`\bar z` has caught up (about
:math:`1/(1-\lambda)` steps), so :math:`k` starts low (near 0.5 for the first few thousand steps
at :math:`\lambda = 0.999`, see ``docs/optimizers.md``).

Two recursions for :math:`W` exist (``weight_rule``):

- ``"iros2021"`` (default): :math:`W \leftarrow \beta_1 (W + w)`, Eq. (tadam_modW) and line 11 of
  Algorithm 1 of the 2021 paper, which adopts it from Kobayashi et al. (2021, t-soft update) in
  place of the original rule; the authors' PyTorch package ``tmomentum`` 1.0.1 implements it.
- ``"tnnls2020"``: :math:`W \leftarrow (2\beta_1 - 1)/\beta_1 \, W + w`, the original t-momentum
  rule of the TNNLS 2020 paper (Eq. (tadam_W) of the 2021 paper). It needs :math:`\beta_1 > 1/2`.

Both keep :math:`W = \beta_1/(1-\beta_1)` when :math:`w \equiv 1`, and differ after an outlier.

Every per-leaf statistic lives in a float32 vector with one entry per leaf (in
``jax.tree.leaves`` order) rather than in a params-shaped tree of scalars: the vector is one small
array to update instead of one op per leaf, and tools that map over params-shaped parts of an
optimizer state (``optax.tree.map_params``, sharding specs) correctly leave it alone.

How :math:`D` is summed depends on the number of leaves (``reduction`` of :func:`t_momentum`):
one reduction per leaf for few leaves, a fused reduction over groups of leaves from
:data:`FUSED_MIN_LEAVES` on, where a kernel per leaf would be launch-bound on a GPU.

Overflow policy: for finite inputs every statistic stays finite. :math:`D` saturates at the largest
float32 (a gradient of 1e30 squares to infinity), so :math:`w` underflows towards 0 instead of
becoming NaN, :math:`W` is kept above the smallest normal float32, and :math:`z` is then at most
about 88.7. Non-finite inputs are *not* masked: a NaN gradient propagates into the state, exactly
as it does in ``optax.adam`` (wrap the optimizer in ``optax.apply_if_finite`` to skip such steps).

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

# Which equations this module implements, recorded with checkpoints and results: "iros2021-alg1"
# is Algorithm 1 of the IROS 2021 paper (atmom >= 0.2.0); atmom 0.1.0 computed another z_var
# update and defaulted to the TNNLS 2020 weight rule.
MATHS = "iros2021-alg1"

WeightRule = Literal["iros2021", "tnnls2020"]
WEIGHT_RULES = ("iros2021", "tnnls2020")
# Names of earlier releases, refused with a pointer to the new ones: "paper" was the TNNLS 2020
# rule, which the 2021 paper replaces, and "tmomentum" the rule that is now the default.
_RENAMED_RULES = {"paper": "tnnls2020", "tmomentum": "iros2021"}
Reduction = Literal["auto", "per_leaf", "fused"]
REDUCTIONS = ("auto", "per_leaf", "fused")

# From this many leaves on, "auto" computes D with one fused reduction (fused_mahalanobis_sq).
# Below it the per-leaf sums stay, so small models such as the 22-leaf policy MLP keep their
# results bit for bit (the fused sums are ordered differently).
FUSED_MIN_LEAVES = 64
# Row width of the fused reduction: long enough for an efficient row reduction, short enough
# that padding every leaf to a multiple of it costs little (at most chunk - 1 zeros per leaf).
FUSED_CHUNK = 1024
# Leaves per concatenation in the fused reduction (3 inputs each): GPU fusions take at most
# about a hundred operands, beyond which the terms are written out before the reduction.
FUSED_GROUP = 16
# Width of the later levels that add up each leaf's row sums (a handful of tiny gathers).
_SEGMENT_WIDTH = 32

_F32 = jnp.float32
_F32_MAX = float(np.finfo(np.float32).max)
_F32_TINY = float(np.finfo(np.float32).tiny)


class TMomentumStats(NamedTuple):
    """Per-leaf t-momentum statistics, each a float32 vector with one entry per leaf.

    Attributes:
        weight_sum: :math:`W`, the discounted sum of past Student-t weights.
        z_mean: :math:`\\bar z`, running mean of :math:`\\log(D + \\epsilon)` (adaptive only; stays
            0 for a fixed dof).
        z_var: :math:`\\tilde z`, running variance of :math:`\\log(D + \\epsilon)` (adaptive only).
        k: the dof factor, :math:`\\nu = k d`; ``inf`` gives Adam's momentum.
    """

    weight_sum: jax.Array
    z_mean: jax.Array
    z_var: jax.Array
    k: jax.Array


class TMomentumOutput(NamedTuple):
    """Result of one t-momentum step over all leaves.

    Attributes:
        mu: the new first moments, one array per leaf (dtype of the old ones).
        stats: the new :class:`TMomentumStats`.
        mahalanobis: :math:`D` per leaf (float32 vector), for diagnostics.
        weight: the Student-t weight :math:`w` per leaf (float32 vector).
    """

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


def init_stats(
    sizes: np.ndarray,
    b1: jax.typing.ArrayLike,
    k: jax.typing.ArrayLike,
    *,
    adaptive: bool,
) -> TMomentumStats:
    """Initial statistics for leaves of the given sizes.

    Args:
        sizes: :math:`d` per leaf (see :func:`leaf_sizes`).
        b1: :math:`\\beta_1`; :math:`W_0 = \\beta_1/(1-\\beta_1)`.
        k: the fixed dof factor (``adaptive=False``) or the initial one :math:`k_0`.
        adaptive: whether :math:`\\bar z, \\tilde z` are initialised for Aeschliman's estimator.
    """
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


def mahalanobis_terms(
    g: jax.Array, m: jax.Array, sigma2: jax.Array, eps: jax.typing.ArrayLike
) -> jax.Array:
    """The elementwise terms :math:`(g_j - m_j)^2 / (\\sigma^2_j + \\epsilon)` of :math:`D`, in
    float32 whatever the leaves' dtype."""
    diff = g.astype(_F32) - m.astype(_F32)
    return diff * diff / (sigma2.astype(_F32) + jnp.asarray(eps, _F32))


def mahalanobis_sq(
    g: jax.Array, m: jax.Array, sigma2: jax.Array, eps: jax.typing.ArrayLike
) -> jax.Array:
    """:math:`D = \\sum_j (g_j - m_j)^2 / (\\sigma^2_j + \\epsilon)` in float32, saturating at the
    largest float32 instead of overflowing to infinity (NaN inputs still give NaN)."""
    return saturate(jnp.sum(mahalanobis_terms(g, m, sigma2, eps)))


def _rows_per_leaf(sizes: np.ndarray, chunk: int) -> np.ndarray:
    # At least one (zero) row per leaf, so that an empty leaf still owns a D (of 0).
    return np.maximum(1, -(-sizes.astype(np.int64) // chunk))


def _segment_plan(counts: np.ndarray, width_cap: int) -> list[np.ndarray]:
    """Static gather indices that sum ``counts[i]`` consecutive entries per segment in levels.

    Each level pads every segment to a multiple of ``width`` (pointing at an appended zero) and
    sums rows of ``width``; after the last level every segment is one entry. Returns one
    ``[rows, width]`` int32 index array per level.
    """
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


def fused_mahalanobis_sq(
    grads: Sequence[jax.Array],
    mu: Sequence[jax.Array],
    sigma2: Sequence[jax.Array],
    eps: jax.typing.ArrayLike,
    *,
    chunk: int = FUSED_CHUNK,
    group: int = FUSED_GROUP,
) -> jax.Array:
    """:math:`D` of every leaf (float32 vector) from a few reductions over all leaves at once.

    Each leaf's terms (:func:`mahalanobis_terms`) are flattened, zero-padded to a multiple of
    ``chunk`` and concatenated, ``group`` leaves at a time, into ``[rows, chunk]`` arrays whose
    rows are summed (one reduction per group); the row sums of each leaf are then added up with
    static gathers (two or three tiny levels). So about ``n / group`` reductions replace the
    ``n`` of :func:`mahalanobis_sq` per leaf, which are launch-bound on a GPU at hundreds of
    leaves. Groups rather than one concatenation of everything keep each fusion's operand count
    small. Static indices rather than ``jax.ops.segment_sum`` keep the result deterministic on
    GPUs, where a scatter-add uses atomics. Saturation and NaN propagation are those of
    :func:`mahalanobis_sq`; the sums are ordered differently, so the values agree to float32
    rounding, not bit for bit.

    Written for one example: under ``jax.vmap`` the flattening stays within each example.

    Args:
        grads, mu, sigma2: the leaves :math:`g, m, \\sigma^2` (any float dtypes, same shapes).
        eps: :math:`\\epsilon`.
        chunk: row width of the first reduction (padding costs at most ``chunk - 1`` per leaf).
        group: leaves per concatenation.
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
    sums = jnp.concatenate([
        jnp.concatenate(padded[i : i + group]).reshape(-1, chunk).sum(axis=-1)
        for i in range(0, len(padded), group)
    ])
    for idx in _segment_plan(rows, _SEGMENT_WIDTH):
        sums = jnp.concatenate([sums, jnp.zeros((1,), _F32)])[idx].sum(axis=-1)
    return saturate(sums)


def leaf_mahalanobis_sq(
    grads: Sequence[jax.Array],
    mu: Sequence[jax.Array],
    sigma2: Sequence[jax.Array],
    eps: jax.typing.ArrayLike,
    reduction: Reduction = "auto",
) -> jax.Array:
    """:math:`D` per leaf as a float32 vector, by the ``reduction`` of :func:`t_momentum`."""
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
    if reduction == "auto":
        reduction = "fused" if len(grads) >= FUSED_MIN_LEAVES else "per_leaf"
    if reduction == "fused":
        return fused_mahalanobis_sq(grads, mu, sigma2, eps)
    if len(grads) == 0:
        return jnp.zeros((0,), _F32)
    triples = zip(grads, mu, sigma2, strict=True)
    return jnp.stack([mahalanobis_sq(g, m, s, eps) for g, m, s in triples])


def check_weight_rule(weight_rule: str) -> None:
    """Raise a one-line ``ValueError`` unless ``weight_rule`` is one of :data:`WEIGHT_RULES`."""
    if weight_rule in _RENAMED_RULES:
        raise ValueError(
            f"weight_rule={weight_rule!r} was renamed: use {_RENAMED_RULES[weight_rule]!r} "
            f"(one of {WEIGHT_RULES}; see atmom.optim.tmomentum)"
        )
    if weight_rule not in WEIGHT_RULES:
        raise ValueError(f"weight_rule must be one of {WEIGHT_RULES}, got {weight_rule!r}")


def aeschliman_step(
    z_mean: jax.Array,
    z_var: jax.Array,
    mahalanobis: jax.Array,
    trigamma: jax.typing.ArrayLike,
    decay: jax.typing.ArrayLike,
    eps: jax.typing.ArrayLike,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    r"""One step of Aeschliman's dof estimator on :math:`z = \log(D + \epsilon)`, elementwise.

    Lines 3-7 of Algorithm 1 (Ilboudo et al., 2021) with :math:`\nu = k d`:

    .. math::

        \tilde z \leftarrow \lambda \tilde z + \lambda(1-\lambda)(z - \bar z)^2, \quad
        \bar z \leftarrow \lambda \bar z + (1-\lambda) z, \quad
        b = \max(\epsilon, \tilde z - \psi_1(d/2)), \quad k = (1 + \sqrt{1 + 4b}) / b

    ``trigamma`` is :math:`\psi_1(d/2)` (:func:`trigamma_half`). Every argument may be a scalar
    (one leaf, as the fused training step calls it) or a vector (all leaves).

    Returns:
        ``(z_mean, z_var, k)`` after this step; ``z_var`` uses the previous ``z_mean``.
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


def aeschliman_dof(
    z_mean: jax.Array,
    z_var: jax.Array,
    mahalanobis: jax.Array,
    sizes: np.ndarray,
    decay: jax.typing.ArrayLike,
    eps: jax.typing.ArrayLike,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """:func:`aeschliman_step` for leaves of the given sizes (:math:`\\psi_1(d/2)` from ``sizes``).

    Returns:
        ``(z_mean, z_var, k)`` after this step.
    """
    return aeschliman_step(z_mean, z_var, mahalanobis, trigamma_half(sizes), decay, eps)


def student_t_weight(
    mahalanobis: jax.Array, k: jax.Array, sizes: np.ndarray | float
) -> jax.Array:
    """:math:`w = (\\nu + d)/(\\nu + D)` with :math:`\\nu = k d`; exactly 1 when :math:`\\nu` is
    infinite (``k = inf``, or so large that it overflows). ``sizes`` is :math:`d`, per leaf or a
    scalar."""
    d = jnp.asarray(sizes, _F32)
    nu = k * d
    finite_w = (nu + d) / (nu + mahalanobis)
    return jnp.where(jnp.isinf(nu), jnp.ones_like(finite_w), finite_w)


def momentum_coefficients(
    weight_sum: jax.Array,
    w: jax.Array,
    k: jax.Array,
    b1: jax.typing.ArrayLike,
    weight_rule: WeightRule = "iros2021",
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Mixing coefficients ``(beta, one_minus_beta, new_weight_sum)`` of the t-momentum.

    The new moment is ``one_minus_beta * g + beta * m`` (lines 9-10 of Algorithm 1) and the new
    weight sum follows ``weight_rule`` (line 11 for ``"iros2021"``). Works elementwise. Where
    ``k`` is infinite the coefficients are ``b1`` and ``1 - b1`` computed exactly as
    ``optax.scale_by_adam`` computes them (and :math:`W` is left as it is), so the result is
    bit-identical to Adam's first moment.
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


def mix_moment(
    g: jax.Array, m: jax.Array, beta: jax.typing.ArrayLike, one_minus: jax.typing.ArrayLike
) -> jax.Array:
    """The new first moment ``one_minus * g + beta * m`` (lines 9-10 of Algorithm 1) from the
    coefficients of :func:`momentum_coefficients`, elementwise, each product in the dtype of its
    leaf."""
    return (jnp.asarray(one_minus).astype(g.dtype) * g
            + jnp.asarray(beta).astype(m.dtype) * m)


def t_momentum(
    grads: Sequence[jax.Array],
    mu: Sequence[jax.Array],
    sigma2: Sequence[jax.Array],
    stats: TMomentumStats,
    *,
    b1: jax.typing.ArrayLike,
    eps: jax.typing.ArrayLike,
    dof_decay: jax.typing.ArrayLike | None = None,
    weight_rule: WeightRule = "iros2021",
    reduction: Reduction = "auto",
) -> TMomentumOutput:
    r"""One t-momentum step for a list of leaves (the shared core of all t-momentum optimizers).

    Args:
        grads: the gradient leaves :math:`g`.
        mu: the previous first moments :math:`m` (any float dtype; the result keeps it).
        sigma2: the previous variance estimates :math:`\sigma^2` (e.g. Adam's :math:`v` before this
            step's update, not bias corrected).
        stats: the previous :class:`TMomentumStats`, one entry per leaf.
        b1: :math:`\beta_1`.
        eps: :math:`\epsilon` in :math:`D`, in :math:`\log(D+\epsilon)` and as the floor of
            :math:`b`.
        dof_decay: :math:`\lambda` of Aeschliman's estimator; ``None`` keeps ``stats.k`` fixed
            (t-momentum), a value re-estimates it (At-momentum). This is the only static switch.
        weight_rule: ``"iros2021"`` (default, Algorithm 1) or ``"tnnls2020"``, the :math:`W`
            recursion (module docstring).
        reduction: how the per-leaf :math:`D` are summed. ``"per_leaf"``: one reduction per leaf
            (:func:`mahalanobis_sq`). ``"fused"``: one reduction over all leaves at once
            (:func:`fused_mahalanobis_sq`); on a GPU one kernel per leaf is launch-bound when
            there are hundreds of leaves. ``"auto"`` (default): fused from
            :data:`FUSED_MIN_LEAVES` leaves on, per leaf below, so small models keep
            bit-identical results. The two agree to float32 rounding.

    Returns:
        A :class:`TMomentumOutput`.
    """
    sizes = leaf_sizes(grads)
    check_weight_rule(weight_rule)
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
    if len(grads) == 0:
        empty = jnp.zeros((0,), _F32)
        return TMomentumOutput(mu=[], stats=stats, mahalanobis=empty, weight=empty)
    # D as one vector, so the scalar bookkeeping below is a handful of small vector ops whatever
    # the number of leaves.
    dist = leaf_mahalanobis_sq(grads, mu, sigma2, eps, reduction)
    if dof_decay is None:
        z_mean, z_var, k = stats.z_mean, stats.z_var, stats.k
    else:
        z_mean, z_var, k = aeschliman_dof(stats.z_mean, stats.z_var, dist, sizes, dof_decay, eps)
    w = student_t_weight(dist, k, sizes)
    beta, one_minus, weight_sum = momentum_coefficients(stats.weight_sum, w, k, b1, weight_rule)
    new_mu = [
        mix_moment(g, m, beta[i], one_minus[i])
        for i, (g, m) in enumerate(zip(grads, mu, strict=True))
    ]
    new_stats = TMomentumStats(weight_sum=weight_sum, z_mean=z_mean, z_var=z_var, k=k)
    return TMomentumOutput(mu=new_mu, stats=new_stats, mahalanobis=dist, weight=w)
