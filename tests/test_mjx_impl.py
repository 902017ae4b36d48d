"""The MJX implementation switch of both tasks: config checks, and MuJoCo Warp against MJX's JAX."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs

N_ENVS, N_STEPS = 2, 3


@pytest.mark.parametrize("task", ["qbchain", "dclaw"])
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"impl": "bullet"}, "impl must be one of"),
        ({"impl": "warp"}, "impl='warp' needs naconmax"),
        ({"naconmax": 64}, "need impl='warp'"),
        ({"impl": "warp", "naconmax": 0}, "naconmax must be a positive int"),
        ({"impl": "warp", "naconmax": 64, "njmax": 2.5}, "njmax must be a positive int"),
        ({"impl": "warp", "naconmax": True}, "naconmax must be a positive int"),
    ],
)
def test_bad_impl_config(task, kwargs, match):
    with pytest.raises(ValueError, match=match):
        envs.make(task, **kwargs)


def _rollout(env, keys):
    """N_STEPS control steps of each env holding its joints near the reset pose."""
    nu = env.action_size

    def run(keys):
        state = jax.vmap(env.reset)(keys)

        def body(s, k):
            # Small moves about the current angles: contacts and actuators work, nothing violent
            # enough for the two solvers' few iterations to settle on different solutions.
            noise = jax.random.uniform(k, (keys.shape[0], nu), minval=-0.05, maxval=0.05)
            s = jax.vmap(env.step)(s, s.obs[:, :nu] + noise)
            return s, (s.obs, s.metrics["success"])

        return jax.lax.scan(body, state, jax.random.split(jax.random.PRNGKey(7), N_STEPS))[1]

    return jax.jit(run)(keys)


@pytest.mark.parametrize("task", ["qbchain", "dclaw"])
def test_warp_matches_jax(task):
    pytest.importorskip("warp")
    keys = jax.random.split(jax.random.PRNGKey(0), N_ENVS)
    env_jax = envs.make(task)
    env_warp = envs.make(task, impl="warp", naconmax=16 * N_ENVS)
    assert env_jax.impl == "jax" and env_warp.impl == "warp"
    obs_j, succ_j = _rollout(env_jax, keys)
    obs_w, succ_w = _rollout(env_warp, keys)
    assert obs_w.shape == obs_j.shape == (N_STEPS, N_ENVS, env_jax.observation_size)
    assert obs_w.dtype == jnp.float32
    assert np.all(np.isfinite(obs_w))
    # Same model, two engines: agreement to float32 solver noise, not bit-identity.
    np.testing.assert_allclose(obs_w, obs_j, atol=1e-3, rtol=1e-3)
    np.testing.assert_array_equal(succ_w, succ_j)


def test_evaluate_rejects_warp_envs():
    pytest.importorskip("warp")
    from atmom.evaluate import make_evaluate

    env = envs.make("qbchain", impl="warp", naconmax=16)
    with pytest.raises(ValueError, match="impl='jax'"):
        make_evaluate(env, lambda params, obs: obs[..., :4], budget=2)
