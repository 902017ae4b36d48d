"""BCND iterative reweighting on a synthetic dataset with a share of random (corrupted) actions."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atmom.bc import bcnd
from atmom.bc.train import TrainConfig, make_train, seed_keys

SEEDS = [1, 2]
CORRUPT = 0.3


class _Data(NamedTuple):
    obs: np.ndarray
    actions: np.ndarray
    val_obs: np.ndarray
    val_actions: np.ndarray


def _expert(w, s):
    return np.tanh(s @ w)


@pytest.fixture(scope="module")
def problem():
    """2000 samples of a = tanh(s W) + 0.05 noise, 30 % replaced by uniform random actions; a
    clean validation split and a clean test set of noise-free targets."""
    rng = np.random.default_rng(0)
    w = rng.standard_normal((3, 2))
    n = 2000
    s = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    a = _expert(w, s) + 0.05 * rng.standard_normal((n, 2))
    bad = rng.uniform(size=n) < CORRUPT
    a = np.where(bad[:, None], rng.uniform(-1, 1, (n, 2)), a).astype(np.float32)
    vs = rng.uniform(-1, 1, (500, 3)).astype(np.float32)
    va = (_expert(w, vs) + 0.05 * rng.standard_normal((500, 2))).astype(np.float32)
    ts = rng.uniform(-1, 1, (2000, 3)).astype(np.float32)
    return _Data(s, a, vs, va), bad, ts, _expert(w, ts).astype(np.float32)


TRAIN = TrainConfig(hidden_sizes=(32, 32), num_steps=2000, batch_size=64, eval_every=500,
                    log_dof_every=100, chunk_size=2000)


@pytest.fixture(scope="module")
def runs(problem):
    data = problem[0]
    ours = bcnd.fit_bcnd(bcnd.BCNDConfig(rounds=3, train=TRAIN), data, SEEDS)
    plain = jax.jit(jax.vmap(make_train(TRAIN, data)))(seed_keys(SEEDS))
    return ours, plain


def _clean_rmse(params, test_obs, test_actions):
    mean, _ = TRAIN.policy(3, 2).distribution(params, jnp.asarray(test_obs))
    return float(jnp.sqrt(jnp.mean(jnp.sum((mean - test_actions) ** 2, axis=-1))))


@pytest.mark.slow
def test_corrupted_samples_lose_weight_after_round_1(problem, runs):
    _, bad, _, _ = problem
    w = np.asarray(runs[0].weights)  # (seeds, rounds, N)
    assert w.shape == (len(SEEDS), 3, bad.size)
    np.testing.assert_array_equal(w[:, 0], 1.0)
    for seed_w in w[:, 1]:
        clean, corrupt = seed_w[~bad], seed_w[bad]
        # Measured: mean weight ~1.32 on clean samples, ~0.22 on corrupted ones.
        assert corrupt.mean() < 0.4 * clean.mean(), (corrupt.mean(), clean.mean())
        # Not only the means: most corrupted samples weigh less than the median clean one.
        assert np.mean(np.median(clean) > corrupt) > 0.8
    # Round 2 separates further (measured ~0.04 on corrupted samples).
    assert np.all(w[:, 2][:, bad].mean(axis=1) < w[:, 1][:, bad].mean(axis=1))


@pytest.mark.slow
def test_weights_have_mean_one_and_ess_falls(runs):
    w = np.asarray(runs[0].weights)
    np.testing.assert_allclose(w.mean(axis=-1), 1.0, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(runs[0].next_weights).mean(axis=-1), 1.0, rtol=1e-4)
    ess = np.asarray(runs[0].ess)
    np.testing.assert_allclose(ess[:, 0], 1.0, rtol=1e-6)
    # Measured: 0.65 after round 1 and 0.50 after round 2 (the weights also concentrate among
    # clean samples, so ESS falls below their 70 % share).
    assert np.all(np.diff(ess, axis=1) < 0), ess
    assert np.all(ess[:, -1] > 0.3), ess


@pytest.mark.slow
def test_bcnd_beats_plain_bc_on_clean_targets(problem, runs):
    _, _, test_obs, test_actions = problem
    ours, plain = runs
    for i in range(len(SEEDS)):
        take = lambda tree, i=i: jax.tree.map(lambda x: x[i], tree)
        e_ours = _clean_rmse(take(ours.best_params), test_obs, test_actions)
        e_plain = _clean_rmse(take(plain.best_params), test_obs, test_actions)
        # Measured: ~0.06 vs ~0.19 (plain BC's mean is pulled 30 % of the way to the random
        # actions' mean).
        assert e_ours < 0.6 * e_plain, (e_ours, e_plain)
    # Each round fits the clean validation split better than the one before.
    assert np.all(np.diff(np.asarray(ours.best_val_nll), axis=1) < 0)


@pytest.mark.slow
def test_single_round_is_uniform_weights(problem):
    tc = TrainConfig(hidden_sizes=(8,), num_steps=20, batch_size=8, eval_every=10,
                     log_dof_every=10, chunk_size=20)
    res = jax.jit(bcnd.make_train(bcnd.BCNDConfig(rounds=1, train=tc), problem[0]))(
        seed_keys([5])[0])
    np.testing.assert_array_equal(res.weights, 1.0)
    assert res.weights.shape == (1, problem[0].obs.shape[0])
    assert res.val_nll.shape == (1, 2) and bool(jnp.all(jnp.isfinite(res.val_nll)))


def test_normalized_weights():
    ll = jnp.asarray([-1e4, -50.0, 0.0, 30.0, 80.0], jnp.float32)
    w = bcnd.normalized_weights(ll)
    assert bool(jnp.all(jnp.isfinite(w)))
    np.testing.assert_allclose(float(jnp.mean(w)), 1.0, rtol=1e-5)
    assert bool(jnp.all(jnp.diff(w) >= 0))
    np.testing.assert_allclose(bcnd.normalized_weights(jnp.full((4,), -7.0)), 1.0, rtol=1e-6)


def test_bad_input_is_rejected(problem):
    with pytest.raises(ValueError, match="rounds must be >= 1"):
        bcnd.BCNDConfig(rounds=0)
    with pytest.raises(ValueError, match="rounds must be an int"):
        bcnd.BCNDConfig(rounds=True)
    with pytest.raises(ValueError, match="TrainConfig"):
        bcnd.BCNDConfig(train={"num_steps": 10})
    with pytest.raises(ValueError, match="BCNDConfig"):
        bcnd.make_train(TRAIN, problem[0])
    data = problem[0]._replace(actions=problem[0].actions[:10])
    with pytest.raises(ValueError, match="differ in length"):
        bcnd.make_train(bcnd.BCNDConfig(train=TRAIN), data)
    with pytest.raises(ValueError, match="seeds"):
        bcnd.fit_bcnd(bcnd.BCNDConfig(train=TRAIN), problem[0], [])
    assert bcnd.BCNDConfig(rounds=2, train=TRAIN).to_dict()["rounds"] == 2


@pytest.mark.slow
def test_batched_nll_equals_one_pass(problem):
    # BCND's validation NLL and its next weights computed val_batch_size samples at a time (3 here:
    # a ragged last batch on both sets) equal those of one pass over all the samples.
    kw = dict(hidden_sizes=(8,), num_steps=20, batch_size=8, eval_every=10, log_dof_every=10,
              chunk_size=20)
    key = seed_keys([5])[0]
    small, whole = (
        jax.jit(bcnd.make_train(bcnd.BCNDConfig(rounds=2, train=TrainConfig(**kw,
                                                                             val_batch_size=vb)),
                                problem[0]))(key)
        for vb in (3, 1 << 20))
    np.testing.assert_allclose(small.val_nll, whole.val_nll, rtol=1e-5)
    # Weights are exp(log-likelihood - logsumexp): the forward passes' float round-off grows by
    # the log-likelihood's magnitude on the near-zero weights.
    np.testing.assert_allclose(small.next_weights, whole.next_weights, rtol=1e-3, atol=1e-6)
    assert problem[0].obs.shape[0] % 3 and problem[0].val_obs.shape[0] % 3


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_a_round_is_the_train_loop_with_weights(problem):
    # Round r trains with atmom.bc.train's own loop from fold_in(key, r): round 0's weights are
    # all ones, so its policy is plain BC's from that key, bit for bit.
    tc = TrainConfig(hidden_sizes=(8,), num_steps=20, batch_size=8, eval_every=10,
                     log_dof_every=10, chunk_size=20, obs_noise=0.05)
    key = seed_keys([5])[0]
    res = jax.jit(bcnd.make_train(bcnd.BCNDConfig(rounds=1, train=tc), problem[0]))(key)
    plain = jax.jit(make_train(tc, problem[0]))(jax.random.fold_in(key, 0))
    jax.tree.map(np.testing.assert_array_equal, res.best_params, plain.best_params)
    np.testing.assert_array_equal(res.val_nll[0], plain.metrics.val_nll)


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_weighted_nll():
    policy = TrainConfig(hidden_sizes=(8,)).policy(3, 2)
    params = {"net": policy.init_net(jax.random.PRNGKey(0)), "obs_mean": jnp.zeros(3),
              "obs_std": jnp.ones(3)}
    obs, actions = jnp.ones((4, 3)), jnp.zeros((4, 2))
    w = jnp.asarray([0.0, 1.0, 2.0, 1.0])
    per_sample = policy.nll(params, obs[:1], actions[:1])  # all four samples are the same
    np.testing.assert_allclose(policy.nll(params, obs, actions, w), per_sample, rtol=1e-6)
    np.testing.assert_array_equal(policy.nll(params, obs, actions, jnp.ones(4)),
                                  policy.nll(params, obs, actions))
