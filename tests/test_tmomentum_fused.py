"""The fused reduction of the per-leaf Mahalanobis distances against the per-leaf sums and against
the float64 transcription of Algorithm 1 (At-Adam on more leaves than the fused threshold)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from algorithm1 import assert_matches, heavy_stream, run_with_stats
from algorithm1 import at_adam as reference_at_adam

import atmom
from atmom.optim import tmomentum

F32_MAX = float(np.finfo(np.float32).max)


def _tree(seed, shapes, dtype=jnp.float32):
    """(g, m, sigma2) leaf lists with sigma2 > 0 spread over a few decades."""
    rng = np.random.default_rng(seed)
    g = [jnp.asarray(rng.normal(size=s), dtype) for s in shapes]
    m = [jnp.asarray(rng.normal(size=s), dtype) for s in shapes]
    v = [jnp.asarray(10.0 ** rng.uniform(-3, 1, size=s), dtype) for s in shapes]
    return g, m, v


def _mixed_shapes(n, seed=0):
    """n shapes: scalars, d = 1, empty, around the chunk size, multi-chunk and nd leaves."""
    rng = np.random.default_rng(seed)
    fixed = [(), (1,), (0,), (1023,), (1024,), (1025,), (3, 700), (2, 3, 4), (5000,)]
    rest = [tuple(int(x) for x in rng.integers(1, 40, size=rng.integers(1, 3)))
            for _ in range(n - len(fixed))]
    return fixed + rest


# Jitted, as the optimizers run them: eager, each leaf shape's few ops would compile one by one
# (a minute for the 120 mixed leaves below).
_per_leaf = jax.jit(lambda g, m, v: tmomentum.leaf_mahalanobis_sq(g, m, v, 1e-8, "per_leaf"))
_fused = jax.jit(lambda g, m, v: tmomentum.leaf_mahalanobis_sq(g, m, v, 1e-8, "fused"))


def _both(g, m, v):
    return np.asarray(_per_leaf(g, m, v)), np.asarray(_fused(g, m, v))


@pytest.fixture(scope="module")
def fused_fn():
    """One jitted fused reduction shared by the tests that call it on the same structure."""
    return jax.jit(lambda g, m, v: tmomentum.fused_mahalanobis_sq(g, m, v, 1e-8))


@pytest.mark.slow
def test_fused_matches_per_leaf_on_many_mixed_leaves(fused_fn):
    g, m, v = _tree(1, _mixed_shapes(120))
    per = np.asarray(_per_leaf(g, m, v))
    fused = np.asarray(fused_fn(g, m, v))
    assert fused.shape == (120,) and fused.dtype == np.float32
    np.testing.assert_allclose(fused, per, rtol=1e-5)
    assert fused[2] == 0.0  # the empty leaf


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
@pytest.mark.parametrize(("chunk", "group"), [(1, 16), (3, 1), (4, 2), (64, 100)])
def test_small_chunks_exercise_several_segment_levels(chunk, group):
    # 5000 / 4 = 1250 rows for one leaf: three levels of width 32 before one entry per leaf.
    g, m, v = _tree(2, [(5000,), (), (7,), (0,), (33, 3), (1,)])
    per = np.asarray(_per_leaf(g, m, v))
    fused = np.asarray(tmomentum.fused_mahalanobis_sq(g, m, v, 1e-8, chunk=chunk, group=group))
    np.testing.assert_allclose(fused, per, rtol=1e-5)


def test_segment_plan_sums_consecutive_counts():
    rng = np.random.default_rng(3)
    counts = rng.integers(1, 2000, size=50)
    values = rng.random(int(counts.sum()))
    sums = values
    for idx in tmomentum._segment_plan(counts, 32):
        sums = np.concatenate([sums, [0.0]])[idx].sum(axis=-1)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    np.testing.assert_allclose(sums, np.add.reduceat(values, starts), rtol=1e-12)


@pytest.mark.parametrize("dtype", [jnp.bfloat16, jnp.float16])
def test_low_precision_leaves_sum_in_float32_under_jit(dtype):
    shapes = [(300,), (17, 5), (), (2048,)] * 20
    g, m, v = _tree(4, shapes, dtype)
    per = np.asarray(_per_leaf(g, m, v))
    fused = np.asarray(jax.jit(lambda *a: tmomentum.fused_mahalanobis_sq(*a, 1e-8))(g, m, v))
    assert fused.dtype == np.float32
    np.testing.assert_allclose(fused, per, rtol=1e-5)
    # Also the same as summing the bf16 values promoted to float32 in float64.
    ref = [np.sum((np.float64(np.asarray(a, np.float32)) - np.asarray(b, np.float32)) ** 2
                  / (np.asarray(c, np.float32) + 1e-8)) for a, b, c in zip(g, m, v, strict=True)]
    np.testing.assert_allclose(fused, ref, rtol=1e-5)


def test_zeros_give_zero_and_huge_values_saturate():
    shapes = [(5,), (), (2000,), (1,)] * 20
    zeros = [jnp.zeros(s, jnp.float32) for s in shapes]
    per, fused = _both(zeros, zeros, zeros)
    np.testing.assert_array_equal(fused, 0.0)
    huge = [jnp.full(s, 1e30, jnp.float32) for s in shapes]
    per, fused = _both(huge, [-x for x in huge], zeros)
    np.testing.assert_array_equal(fused, F32_MAX)
    np.testing.assert_array_equal(per, F32_MAX)


def test_nan_propagates_to_its_leaf_only():
    g, m, v = _tree(5, [(10,), (3000,), ()] * 30)
    g[1] = g[1].at[2500].set(jnp.nan)
    g[5] = jnp.asarray(jnp.nan, jnp.float32)
    per, fused = _both(g, m, v)
    np.testing.assert_array_equal(np.isnan(fused), np.isnan(per))
    assert np.isnan(fused[[1, 5]]).all() and np.isnan(fused).sum() == 2


@pytest.mark.slow
def test_fused_under_vmap_keeps_examples_apart():
    shapes = [(), (1,), (40,), (1500,), (3, 4)] * 15
    seeds = 3
    trees = [_tree(10 + s, shapes) for s in range(seeds)]
    stacked = [[jnp.stack([t[j][i] for t in trees]) for i in range(len(shapes))] for j in range(3)]
    fused = jax.vmap(lambda g, m, v: tmomentum.fused_mahalanobis_sq(g, m, v, 1e-8))(*stacked)
    assert fused.shape == (seeds, len(shapes))
    for s in range(seeds):
        per = _per_leaf(*trees[s])
        np.testing.assert_allclose(fused[s], per, rtol=1e-5)


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_auto_switches_at_the_threshold():
    n = tmomentum.FUSED_MIN_LEAVES
    g, m, v = _tree(6, [(33,), (), (1100,)] * (n // 3 + 1))
    for count, expected in ((n - 1, "per_leaf"), (n, "fused")):
        args = (g[:count], m[:count], v[:count], 1e-8)
        auto = tmomentum.leaf_mahalanobis_sq(*args, "auto")
        np.testing.assert_array_equal(auto, tmomentum.leaf_mahalanobis_sq(*args, expected))


@pytest.mark.slow
def test_policy_sized_trees_are_bit_identical_to_per_leaf_default():
    # The paper's MLP has 22 leaves: t_momentum's default must give the per-leaf sums exactly.
    shapes = [(12, 100), (100,)] + [(100,), (100,), (100, 100), (100,)] * 4 + [(100, 8), (8,)]
    g, m, v = _tree(7, shapes)
    stats = tmomentum.init_stats(tmomentum.leaf_sizes(g), 0.9, 1.0, adaptive=True)
    kw = {"b1": 0.9, "eps": 1e-8, "dof_decay": 0.999}
    auto = tmomentum.t_momentum(g, m, v, stats, **kw)
    per = tmomentum.t_momentum(g, m, v, stats, reduction="per_leaf", **kw)
    np.testing.assert_array_equal(auto.mahalanobis, per.mahalanobis)
    for a, b in zip(auto.mu, per.mu, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_fused_and_per_leaf_cores_follow_the_same_trajectory():
    # 80 steps of the adaptive core with each reduction on the same heavy-tailed stream: the
    # float32 rounding differences of D must not grow into different trajectories.
    shapes = [(1,), (), (50,), (1500,)] * 20
    grads = [jnp.asarray(x) for x in heavy_stream(31, shapes, 80)]
    sigma2 = [jnp.ones(s, jnp.float32) for s in shapes]
    stats0 = tmomentum.init_stats(tmomentum.leaf_sizes(sigma2), 0.9, 1.0, adaptive=True)

    def run(reduction):
        def step(carry, g):
            mu, stats = carry
            out = tmomentum.t_momentum(list(g), mu, sigma2, stats, b1=0.9, eps=1e-8,
                                       dof_decay=0.99, reduction=reduction)
            return (out.mu, out.stats), (out.stats.k, out.mahalanobis)

        mu0 = [jnp.zeros(s, jnp.float32) for s in shapes]
        (mu, _), hist = jax.jit(lambda gs: jax.lax.scan(step, (mu0, stats0), gs))(grads)
        return mu, hist

    mu_f, (k_f, d_f) = run("fused")
    mu_p, (k_p, d_p) = run("per_leaf")
    np.testing.assert_allclose(d_f, d_p, rtol=1e-5)
    np.testing.assert_allclose(k_f, k_p, rtol=1e-4)
    for a, b in zip(mu_f, mu_p, strict=True):
        # atol: entries that cancel to ~1e-3 out of gradients of order 1 .. 1e3.
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_jit_traces_once_for_repeated_calls():
    traces = []

    def f(g, m, v):
        traces.append(1)
        return tmomentum.fused_mahalanobis_sq(g, m, v, 1e-8)

    jf = jax.jit(f)
    shapes = [(4,), ()] * 40
    for seed in (8, 9):
        jax.block_until_ready(jf(*_tree(seed, shapes)))
    assert len(traces) == 1


def test_unknown_reduction_and_bad_chunk_are_rejected():
    g, m, v = _tree(0, [(3,)])
    stats = tmomentum.init_stats(tmomentum.leaf_sizes(g), 0.9, 1.0, adaptive=False)
    with pytest.raises(ValueError, match="reduction"):
        tmomentum.t_momentum(g, m, v, stats, b1=0.9, eps=1e-8, reduction="segments")
    with pytest.raises(ValueError, match="chunk"):
        tmomentum.fused_mahalanobis_sq(g, m, v, 1e-8, chunk=0)
    with pytest.raises(ValueError, match="group"):
        tmomentum.fused_mahalanobis_sq(g, m, v, 1e-8, group=0)


@pytest.mark.slow
def test_at_adam_on_many_leaves_matches_float64_algorithm_1():
    # 70 leaves (> FUSED_MIN_LEAVES), so atmom.at_adam's default takes the fused path.
    shapes = [(1,), (3,), (6, 5), (2, 2, 3), (1200,)] * 14
    assert len(shapes) >= tmomentum.FUSED_MIN_LEAVES
    steps, lr, b1, b2, eps, k0, lam = 60, 1e-2, 0.9, 0.999, 1e-8, 1.0, 0.9
    grads = heavy_stream(21, shapes, steps)
    tx = atmom.at_adam(lr, b1=b1, b2=b2, eps=eps, k_init=k0, dof_decay=lam)
    got = run_with_stats(tx, grads)
    # k to 2e-3: b = z_var - psi_1(d/2) cancels for some d = 1 leaves and amplifies float32
    # rounding; the per-leaf reduction gives the same worst error here (1.08e-3, measured), so it
    # is not the fused sums'.
    assert_matches(got, reference_at_adam(grads, lr, b1, b2, eps, k0, lam), k_rtol=2e-3)
