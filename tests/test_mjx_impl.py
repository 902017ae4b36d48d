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


@pytest.mark.slow
# qbchain's Warp physics against its JAX physics is test_evaluate_warp_matches_jax below (through
# the evaluator, the path experiments take): a second pair of qbchain programs here would add a
# minute of compiling and no new check.
@pytest.mark.parametrize("task", ["dclaw"])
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


@pytest.mark.slow
def test_warp_overflows_and_usage():
    pytest.importorskip("warp")
    from envs.mjx_env import warp_overflows, warp_usage

    keys = jax.random.split(jax.random.PRNGKey(0), N_ENVS)
    roomy = envs.make("qbchain", impl="warp", naconmax=16 * N_ENVS)
    tight = envs.make("qbchain", impl="warp", naconmax=1)  # the cube alone rests on 4 contacts

    def settled(env):  # one control step holding the arm: the cube drops onto the table
        @jax.jit
        def run(keys):
            s = jax.vmap(env.reset)(keys)
            return jax.vmap(env.step)(s, s.obs[:, :env.action_size]).pipeline_state

        return run(keys)

    states = [settled(e) for e in (roomy, tight)]
    assert warp_overflows(states[0]) == ""
    assert "NARROWPHASE" in warp_overflows(states[1]).split("|")

    # The same states' buffer use: each cube rests on the table on 4 corner contacts, 4 pyramidal
    # friction rows each; the 1-slot pool keeps one contact but counts all it was asked for.
    roomy_use = jax.jit(warp_usage)(states[0])
    assert {k: int(v) for k, v in roomy_use.items()} == {
        "contacts": 4 * N_ENVS, "contacts_max_env": 4, "rows_max_env": 16}
    assert all(v.dtype == jnp.int32 and v.shape == () for v in roomy_use.values())
    tight_use = {k: int(v) for k, v in warp_usage(states[1]).items()}
    assert tight_use["contacts_max_env"] == 1 and tight_use["contacts"] > 1

    jax_data = jax.jit(jax.vmap(envs.make("qbchain").reset))(keys).pipeline_state
    for fn in (warp_usage, warp_overflows):
        with pytest.raises(ValueError, match="needs the mjx.Data of an impl='warp' env"):
            fn(jax_data)


@pytest.mark.slow
def test_warp_box_box_is_mujoco_c():
    """qbchain.xml disables native CCD so that MuJoCo Warp collides boxes with its box-box
    primitive, the one of MuJoCo C (which, like MJX's JAX physics, ignores the flag for boxes):
    a tilted cube dropped into the box then follows MuJoCo C to float32 round-off (Warp's
    general convex path, the default, is 3e-3 off here)."""
    pytest.importorskip("warp")
    import mujoco
    from mujoco import mjx

    env = envs.make("qbchain")
    m = env.mj_model
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_NATIVECCD
    d = mujoco.MjData(m)
    d.qpos[4:7] = [0.01, 0.22, 0.05]  # above the box's floor, whose centre is (0, 0.22)
    d.qpos[7:11] = np.array([0.97, 0.1, 0.2, 0.05]) / np.linalg.norm([0.97, 0.1, 0.2, 0.05])
    qpos0, n = d.qpos.copy(), 300
    ref = []
    for _ in range(n):
        mujoco.mj_step(m, d)
        ref.append(d.qpos.copy())
    ref = np.array(ref)
    assert ref[:, 6].min() < 0.03 and ref[-1, 6] > 0.02  # it landed on the floor and rests there

    mw = mjx.put_model(m, impl="warp")
    dw = mjx.make_data(m, impl="warp", naconmax=16, njmax=100)

    @jax.jit
    @jax.vmap
    def rollout(qpos):
        def body(dd, _):
            dd = mjx.step(mw, dd)
            return dd, dd.qpos

        return jax.lax.scan(body, dw.replace(qpos=qpos), None, length=n)[1]

    got = np.asarray(rollout(jnp.asarray(qpos0, jnp.float32)[None]))[0]
    np.testing.assert_allclose(got, ref, atol=1e-5)


@pytest.mark.slow
def test_keep_where_under_warp():
    """Merging finished envs' states keeps them per env, and the merge can be stepped again."""
    pytest.importorskip("warp")
    from atmom.bc.evaluate import _keep_where

    env = envs.make("qbchain", impl="warp", naconmax=16 * N_ENVS)
    nu = env.action_size

    @jax.jit
    def run(keys):
        s0 = jax.vmap(env.reset)(keys)
        s1 = jax.vmap(env.step)(s0, s0.obs[:, :nu] + 0.05)
        kept = jax.vmap(_keep_where)(jnp.array([True, False]), s0, s1)
        return s0, s1, kept, jax.vmap(env.step)(kept, kept.obs[:, :nu])

    s0, s1, kept, again = run(jax.random.split(jax.random.PRNGKey(3), N_ENVS))
    assert not np.allclose(s0.pipeline_state.qpos, s1.pipeline_state.qpos)
    np.testing.assert_array_equal(kept.pipeline_state.qpos[0], s0.pipeline_state.qpos[0])
    np.testing.assert_array_equal(kept.pipeline_state.qpos[1], s1.pipeline_state.qpos[1])
    np.testing.assert_array_equal(kept.obs[0], s0.obs[0])
    np.testing.assert_array_equal(kept.obs[1], s1.obs[1])
    assert np.all(np.isfinite(again.obs))


@pytest.mark.slow
def test_evaluate_warp_matches_jax():
    """``make_evaluate`` on a Warp env: the same rollouts as the JAX physics, to solver noise."""
    pytest.importorskip("warp")
    from atmom.bc.evaluate import eval_keys, make_evaluate

    n_models, runs = 2, 2
    env_jax = envs.make("qbchain")
    env_warp = envs.make("qbchain", impl="warp", naconmax=16 * n_models * runs)
    nu = env_jax.action_size

    def act(params, obs):
        return obs[:nu] + params["b"]  # small moves about the current angles

    params = {"b": jnp.array([[0.02, -0.02, 0.01, 0.0], [-0.01, 0.02, 0.0, 0.01]])}
    keys = eval_keys(range(1, runs + 1))
    out_j = make_evaluate(env_jax, act, budget=N_STEPS, record_qpos=True)(params, keys)
    out_w = make_evaluate(env_warp, act, budget=N_STEPS, record_qpos=True)(params, keys)
    assert out_w.qpos.shape == (n_models, runs, N_STEPS + 1, env_jax.mj_model.nq)
    np.testing.assert_allclose(out_w.qpos, out_j.qpos, atol=1e-3, rtol=1e-3)
    np.testing.assert_array_equal(out_w.success_steps, out_j.success_steps)
