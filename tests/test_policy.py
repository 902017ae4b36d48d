"""The Gaussian MLP policy: shapes, bounds, likelihood, act, normalisation."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atmom.bc.policy import GaussianMLP, Policy, gaussian_nll, normalization_stats

OBS_DIM, ACT_DIM = 12, 4


@pytest.fixture(scope="module")
def policy():
    return Policy(OBS_DIM, ACT_DIM, hidden_sizes=(16, 16), log_std_min=-3.0, log_std_max=1.0)


@pytest.fixture(scope="module")
def params(policy):
    rng = np.random.default_rng(0)
    return policy.init(jax.random.PRNGKey(0), rng.normal(size=OBS_DIM), 1 + rng.random(OBS_DIM))


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_default_network_is_the_papers_five_by_hundred():
    net = Policy(OBS_DIM, ACT_DIM).init_net(jax.random.PRNGKey(0))
    dense = sorted(k for k in net if k.startswith("Dense"))
    norms = sorted(k for k in net if k.startswith("LayerNorm"))
    assert len(dense) == 6 and len(norms) == 5
    kernels = [net[f"Dense_{i}"]["kernel"].shape for i in range(6)]
    assert kernels == [(12, 100)] + [(100, 100)] * 4 + [(100, 2 * ACT_DIM)]


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_act_without_key_is_the_mean_for_single_and_batched_obs(policy, params):
    obs = jax.random.normal(jax.random.PRNGKey(1), (7, OBS_DIM))
    mean, _ = policy.distribution(params, obs)
    batched = policy.act(params, obs)
    np.testing.assert_array_equal(batched, mean)
    assert batched.shape == (7, ACT_DIM)
    single = policy.act(params, obs[3])
    assert single.shape == (ACT_DIM,)
    np.testing.assert_allclose(single, mean[3], rtol=1e-5, atol=1e-6)


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_act_with_key_samples_the_gaussian(policy, params):
    obs = jax.random.normal(jax.random.PRNGKey(2), (OBS_DIM,))
    mean, log_std = policy.distribution(params, obs)
    a1 = policy.act(params, obs, jax.random.PRNGKey(3))
    a2 = policy.act(params, obs, jax.random.PRNGKey(4))
    assert a1.shape == (ACT_DIM,)
    assert not np.allclose(a1, mean) and not np.allclose(a1, a2)
    keys = jax.random.split(jax.random.PRNGKey(5), 20_000)
    samples = jax.vmap(lambda k: policy.act(params, obs, k))(keys)
    std = np.exp(np.asarray(log_std))
    # Sample mean within 5 standard errors; sample std within 3%.
    np.testing.assert_array_less(np.abs(samples.mean(0) - mean), 5 * std / math.sqrt(20_000))
    np.testing.assert_allclose(samples.std(0), std, rtol=0.03)


@pytest.mark.slow
def test_log_std_stays_inside_its_bounds(policy, params):
    obs = 1e4 * jax.random.normal(jax.random.PRNGKey(6), (256, OBS_DIM))
    _, log_std = policy.distribution(params, obs)
    assert np.all(np.asarray(log_std) >= -3.0) and np.all(np.asarray(log_std) <= 1.0)
    module = GaussianMLP((8,), 2, -3.0, 1.0)
    p = module.init(jax.random.PRNGKey(0), jnp.zeros(3))
    big = {"params": jax.tree.map(lambda x: 1e3 * jnp.ones_like(x), p["params"])}
    _, ls = module.apply(big, jnp.ones(3))
    np.testing.assert_allclose(ls, 1.0)  # saturates at the upper bound, finite


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_nll_is_the_gaussian_negative_log_likelihood(policy, params):
    key_o, key_a = jax.random.split(jax.random.PRNGKey(7))
    obs = jax.random.normal(key_o, (5, OBS_DIM))
    actions = jax.random.normal(key_a, (5, ACT_DIM))
    mean, log_std = (np.asarray(x, np.float64) for x in policy.distribution(params, obs))
    var = np.exp(2 * log_std)
    a = np.asarray(actions, np.float64)
    expected = np.mean(np.sum(0.5 * (a - mean) ** 2 / var + 0.5 * np.log(2 * np.pi * var), -1))
    np.testing.assert_allclose(policy.nll(params, obs, actions), expected, rtol=1e-5)
    per_sample = gaussian_nll(jnp.zeros(2), jnp.zeros(2), jnp.zeros(2))
    np.testing.assert_allclose(per_sample, math.log(2 * math.pi), rtol=1e-6)


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_observations_are_normalised_with_the_stored_statistics(policy, params):
    obs = jax.random.normal(jax.random.PRNGKey(8), (3, OBS_DIM))
    identity = {**params, "obs_mean": jnp.zeros(OBS_DIM), "obs_std": jnp.ones(OBS_DIM)}
    pre = (obs - params["obs_mean"]) / params["obs_std"]
    np.testing.assert_allclose(
        policy.act(params, obs), policy.act(identity, pre), rtol=1e-5, atol=1e-6
    )


def test_normalization_stats_floor_constant_dimensions():
    obs = np.stack([np.arange(10.0), np.full(10, 3.0)], axis=1)
    mean, std = normalization_stats(obs)
    np.testing.assert_allclose(mean, [4.5, 3.0])
    np.testing.assert_allclose(std, [np.std(np.arange(10.0)), 1.0], rtol=1e-6)
    assert mean.dtype == std.dtype == np.float32


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(obs_dim=0, action_dim=2), "obs_dim and action_dim"),
        (dict(obs_dim=3, action_dim=2, hidden_sizes=()), "hidden_sizes"),
        (dict(obs_dim=3, action_dim=2, hidden_sizes=(10, 0)), "hidden_sizes"),
        (dict(obs_dim=3, action_dim=2, log_std_min=1.0, log_std_max=1.0), "log_std_min"),
    ],
)
def test_bad_policy_configs_are_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Policy(**kwargs)


def test_wrong_observation_dimension_is_rejected(policy, params):
    with pytest.raises(ValueError, match="end in dimension 12"):
        policy.act(params, jnp.zeros((2, 5)))
    with pytest.raises(ValueError, match="obs_mean/obs_std"):
        policy.init(jax.random.PRNGKey(0), np.zeros(5), np.ones(5))
