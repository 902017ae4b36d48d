"""qbchain pick-and-drop: env API, physics sanity, success detection, IK, scripted expert."""

import brax.envs
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper
from mujoco import mjx

import envs
from envs import qbchain
from envs.operators import qbchain_expert as qe


@pytest.fixture(scope="module")
def env():
    return envs.make("qbchain_pick_drop")


@pytest.fixture(scope="module")
def reset(env):
    return jax.jit(env.reset)


@pytest.fixture(scope="module")
def step(env):
    return jax.jit(env.step)


@pytest.mark.slow
def test_shapes_and_dtypes(env, reset, step):
    state = reset(jax.random.PRNGKey(0))
    assert env.observation_size == 12 and env.action_size == 4 and env.backend == "mjx"
    assert state.obs.shape == (12,) and state.obs.dtype == jnp.float32
    assert isinstance(state.pipeline_state, mjx.Data)
    state = step(state, jnp.zeros(4))
    assert state.obs.shape == (12,) and state.obs.dtype == jnp.float32
    assert state.reward.shape == () and state.done.shape == ()
    assert int(state.info["step"]) == 1
    for name in ("success", "cube_height", "cube_box_dist", "cube_grasp_dist", "gripper_opening"):
        assert state.metrics[name].shape == ()
    # The observation is (q, dq, actuator force) of the four joints.
    d = state.pipeline_state
    np.testing.assert_allclose(state.obs[:4], d.qpos[:4], rtol=1e-6)
    np.testing.assert_allclose(state.obs[4:8], d.qvel[:4], rtol=1e-6)
    np.testing.assert_allclose(state.obs[8:], d.actuator_force, rtol=1e-6)


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_determinism_by_seed(reset, step):
    a, b = reset(jax.random.PRNGKey(3)), reset(jax.random.PRNGKey(3))
    c = reset(jax.random.PRNGKey(4))
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_array_equal(a.info["cube_pos"], b.info["cube_pos"])
    assert not np.allclose(a.info["cube_pos"], c.info["cube_pos"])
    action = jnp.array([0.3, -0.5, 1.0, 0.2])
    np.testing.assert_array_equal(step(a, action).obs, step(b, action).obs)


@pytest.mark.slow
def test_vmap_and_brax_wrappers_match_loop(env, reset, step):
    # Brax's own wrappers do the batching, so one compile covers both claims.
    wrapped = VmapWrapper(EpisodeWrapper(env, episode_length=1, action_repeat=1))
    keys = jax.random.split(jax.random.PRNGKey(1), 64)
    actions = jax.random.uniform(jax.random.PRNGKey(2), (64, 4), minval=-1.0, maxval=1.0)
    batched = jax.jit(lambda k, a: wrapped.step(wrapped.reset(k), a))(keys, actions)
    assert batched.obs.shape == (64, 12)
    np.testing.assert_array_equal(batched.done, np.ones(64))  # EpisodeWrapper's budget of 1
    for i in (0, 17, 63):
        single = step(reset(keys[i]), actions[i])
        np.testing.assert_allclose(batched.obs[i], single.obs, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(batched.info["cube_pos"][i], single.info["cube_pos"],
                                   atol=1e-5)


@pytest.mark.slow
def test_random_actions_1000_steps_no_nan(env, reset, step):
    lo, hi = np.asarray(env.ctrl_range[0]), np.asarray(env.ctrl_range[1])
    rng = np.random.default_rng(5)
    # The module's compiled step, 1000 times from two starts (no program of its own to compile).
    for seed in (5, 6):
        state = reset(jax.random.PRNGKey(seed))
        for i in range(1000):
            state = step(state, jnp.asarray(rng.uniform(lo - 0.5, hi + 0.5), jnp.float32))
            if i % 100 == 99:
                assert np.all(np.isfinite(state.obs)), f"non-finite observation after {i + 1}"
                assert np.all(np.isfinite(state.pipeline_state.qpos))
        assert int(state.info["step"]) == 1000 and float(state.done) == 1.0
        # The joints stay within their (soft-limited) ranges, up to constraint softness.
        q = np.asarray(state.pipeline_state.qpos)
        rng_q = env.mj_model.jnt_range[:4]
        assert np.all(q[:4] >= rng_q[:, 0] - 0.1) and np.all(q[:4] <= rng_q[:, 1] + 0.1)


def test_done_at_budget(env, reset, step):
    state = reset(jax.random.PRNGKey(0))
    action = jnp.asarray(qbchain.HOME_QPOS)
    for _ in range(env.config.episode_length - 1):
        state = step(state, action)
    assert float(state.done) == 0.0
    state = step(state, action)
    assert float(state.done) == 1.0 and int(state.info["step"]) == env.config.episode_length


def _hand_built(env, cube_pos, cube_vel=(0.0, 0.0, 0.0)):
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:4] = qbchain.HOME_QPOS
    adr = m.jnt_qposadr[m.joint("object").id]
    d.qpos[adr:adr + 3] = cube_pos
    d.qpos[adr + 3:adr + 7] = (1, 0, 0, 0)
    d.qvel[m.jnt_dofadr[m.joint("object").id]:][:3] = cube_vel
    mujoco.mj_forward(m, d)
    data = mjx.put_data(m, d)
    box = jnp.asarray(m.body("box").pos)
    return float(qbchain.success_from_data(data, m.body("object").id, box, 0.05))


def test_success_detection_on_hand_built_states(env):
    bx, by, _ = env.mj_model.body("box").pos
    resting_in_box = (bx + 0.01, by - 0.02, 0.0235)
    assert _hand_built(env, resting_in_box) == 1.0
    assert _hand_built(env, (0.2, 0.0, qbchain.CUBE_HALF)) == 0.0  # on the table
    assert _hand_built(env, (bx, by, 0.09)) == 0.0  # above the box, not in it
    assert _hand_built(env, (bx + 0.07, by, 0.0235)) == 0.0  # just outside a wall
    assert _hand_built(env, resting_in_box, cube_vel=(0.0, 0.0, -0.5)) == 0.0  # still falling


def test_joint_and_actuator_ranges(env, reset, step):
    m = env.mj_model
    np.testing.assert_allclose(m.jnt_range[:3], [[-2.876, 2.876]] * 3)
    assert np.all(m.jnt_limited[:4])
    np.testing.assert_allclose(m.actuator_ctrlrange[:3], [[-2.876, 2.876]] * 3)
    np.testing.assert_allclose(m.actuator_ctrlrange[3], m.jnt_range[3])
    assert np.all(m.actuator_forcelimited) and np.all(np.abs(m.actuator_forcerange) <= 4.0)
    # Out-of-range targets are clipped to ctrlrange.
    state = step(reset(jax.random.PRNGKey(0)), jnp.array([9.0, -9.0, 9.0, 9.0]))
    ctrl = np.asarray(state.pipeline_state.ctrl)
    np.testing.assert_allclose(ctrl, [2.876, -2.876, 2.876, m.actuator_ctrlrange[3, 1]],
                               rtol=1e-6)


def test_only_explicit_contact_pairs(env):
    m = env.mj_model
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
    assert m.npair == 10
    # MJX has no cylinder-box collider: everything that collides is a box or the table plane.
    types = {int(m.geom_type[g]) for g in np.concatenate([m.pair_geom1, m.pair_geom2])}
    assert types <= {mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_PLANE}


def test_bad_config_and_action(env, step, reset):
    with pytest.raises(ValueError, match="unknown qbchain config"):
        envs.make("qbchain", episode_lenght=40)
    with pytest.raises(ValueError, match="episode_length"):
        envs.make("qbchain", episode_length=-1)
    with pytest.raises(ValueError, match="cube_radius_range"):
        envs.make("qbchain", cube_radius_range=(0.3, 0.2))
    with pytest.raises(ValueError, match="randomize"):
        envs.make("qbchain", randomize="yes")
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        env.step(reset(jax.random.PRNGKey(0)), jnp.zeros(3))


@pytest.mark.slow
def test_no_randomization_fixes_the_start():
    env = envs.make("qbchain", randomize=False)
    r = jax.jit(env.reset)
    a, b = r(jax.random.PRNGKey(0)), r(jax.random.PRNGKey(1))
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_allclose(a.info["cube_pos"][:2], env.config.nominal_cube_xy, atol=1e-6)


def test_brax_registry():
    env = brax.envs.get_environment("qbchain_pick_drop", episode_length=30)
    assert isinstance(env, qbchain.QbChainPickDrop) and env.config.episode_length == 30
    assert isinstance(envs.make("qbchain"), qbchain.QbChainPickDrop)


def test_inverse_kinematics_matches_mujoco(env):
    m = env.mj_model
    geom = qe.arm_geometry(m)
    d = mujoco.MjData(m)
    site = m.site("grasp").id
    rng = np.random.default_rng(0)
    for _ in range(20):
        r, a, z = rng.uniform(0.15, 0.26), rng.uniform(-1.6, 1.6), rng.uniform(0.02, 0.14)
        target = np.array([r * np.cos(a), r * np.sin(a), z])
        q = np.asarray(qe.inverse_kinematics(geom, jnp.asarray(target)))
        d.qpos[:3] = q
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(d.site_xpos[site], target, atol=1e-4)
        np.testing.assert_allclose(qe.forward_kinematics(geom, jnp.asarray(q)), target,
                                   atol=1e-4)


@pytest.fixture(scope="module")
def expert_rollouts(env):
    expert = qe.QbChainExpert(env)
    fn = jax.jit(jax.vmap(lambda k, miss: qe.rollout(env, expert, k, miss), in_axes=(0, None)))
    keys = jax.random.split(jax.random.PRNGKey(2024), 32)
    return {miss: [np.asarray(x) for x in fn(keys, jnp.bool_(miss))] for miss in (False, True)}


@pytest.mark.slow
def test_expert_succeeds(expert_rollouts):
    success, phase, dev = expert_rollouts[False]
    assert success[:, -1].mean() >= 0.95, success[:, -1]
    assert not dev.any()
    first = success.argmax(1)[success.any(1)] + 1
    assert np.median(first) <= 35
    assert np.all(phase[success[:, -1] > 0.5, -1] == qe.DONE)


@pytest.mark.slow
def test_expert_recovers_from_missed_grasp(expert_rollouts):
    success, phase, dev = expert_rollouts[True]
    assert success[:, -1].mean() >= 0.8, success[:, -1]
    # Every episode flags its botched attempt, then stops flagging once it retries.
    assert np.all(dev[:, 0]) and not np.any(dev[:, -1])
    plain = expert_rollouts[False][0]
    assert np.median(success.argmax(1)) > np.median(plain.argmax(1))  # the retry costs steps


def test_expert_protocol_state(env, reset):
    expert = qe.QbChainExpert(env)
    state = reset(jax.random.PRNGKey(0))
    op = expert.init(jax.random.PRNGKey(0), state)
    assert op.phase.dtype == jnp.int32 and op.phase.shape == ()
    assert op.miss_grasp.dtype == jnp.bool_ and not bool(op.miss_grasp)
    action, op2, dev = jax.jit(expert.act)(op, state, jax.random.PRNGKey(1))
    assert action.shape == (4,) and action.dtype == jnp.float32
    assert dev.dtype == jnp.bool_ and dev.shape == ()
    assert type(op2) is type(op)


def test_registry_entry(env):
    spec = env.spec
    assert (spec.name, spec.short_name) == ("qbchain_pick_drop", "qbchain")
    assert env.success_rule == "ever"  # "not able to complete the task within" 40 steps
    assert env.episode_length == spec.episode_budget == 40
    assert spec.obs_noise == 0.03 and spec.demo_hold_steps == 0
    assert type(spec.make_expert(env)).__name__ == "QbChainExpert"
