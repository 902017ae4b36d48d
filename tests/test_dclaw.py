"""D'Claw valve turning: the MJX env (shapes, determinism, vmap, physics sanity, model dimensions,
Brax registry) and the scripted expert (success from randomized starts, missed-stroke recovery)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs.dclaw import RESET_POSE, DClawConfig, DClawTurn, angle_error, is_success
from envs.operators.dclaw_expert import (
    APPROACH,
    DClawExpert,
    DClawExpertConfig,
    claw_geometry,
    finger_ik,
    rollout,
)

T_EPISODE = 200


@pytest.fixture(scope="module")
def env():
    return DClawTurn()


@pytest.fixture(scope="module")
def reset(env):
    return jax.jit(env.reset)


@pytest.fixture(scope="module")
def step(env):
    return jax.jit(env.step)


@pytest.fixture(scope="module")
def vreset(env):
    return jax.jit(jax.vmap(env.reset))


def _hold(env):
    """Joint targets that hold the fingers at the reset pose (clear of the valve)."""
    return jnp.tile(jnp.asarray(RESET_POSE, jnp.float32), 3)


@pytest.mark.slow
def test_shapes_and_dtypes(env, reset, step):
    assert (env.observation_size, env.action_size, env.backend) == (27, 9, "mjx")
    s = reset(jax.random.PRNGKey(0))
    assert s.obs.shape == (27,) and s.obs.dtype == jnp.float32
    s2 = step(s, _hold(env))
    assert s2.obs.shape == (27,) and s2.obs.dtype == jnp.float32
    assert s2.reward.shape == () and s2.done.shape == ()
    assert s2.info["tip_pos"].shape == (3, 3)
    assert int(s2.info["step"]) == 1
    for k in ("success", "valve_angle", "angle_error", "abs_angle_error", "valve_vel"):
        assert s2.metrics[k].shape == ()
    # Finite physics is not flagged (a NaN action is: tests/test_faults.py).
    assert float(s.metrics["nonfinite"]) == 0.0 and float(s2.metrics["nonfinite"]) == 0.0
    # Observation layout: q, dq, target (+cos, sin), theta (+cos, sin), dtheta, success, error.
    o, d = np.asarray(s2.obs), s2.pipeline_state
    np.testing.assert_allclose(o[:9], d.qpos[:9], atol=1e-6)
    np.testing.assert_allclose(o[9:18], d.qvel[:9], atol=1e-6)
    np.testing.assert_allclose(o[18:21], [math.pi, -1.0, 0.0], atol=1e-6)
    theta = float(d.qpos[9])
    np.testing.assert_allclose(o[21:25], [theta, math.cos(theta), math.sin(theta), d.qvel[9]],
                               atol=1e-6)
    assert o[25] == float(s2.metrics["success"])
    np.testing.assert_allclose(o[26], float(s2.metrics["angle_error"]), atol=1e-6)


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_determinism_by_seed(reset, step, env):
    a = reset(jax.random.PRNGKey(3))
    b = reset(jax.random.PRNGKey(3))
    c = reset(jax.random.PRNGKey(4))
    np.testing.assert_array_equal(a.obs, b.obs)
    assert not np.allclose(a.obs, c.obs)
    act = _hold(env) + 0.2
    for _ in range(3):
        a, b = step(a, act), step(b, act)
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_array_equal(a.pipeline_state.qpos, b.pipeline_state.qpos)


@pytest.mark.slow
def test_vmap_and_brax_wrappers_match_loop(env, reset, step):
    # Brax's own wrappers do the batching, so one compiled step covers both claims.
    from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper

    n, t = 64, 4
    wrapped = VmapWrapper(EpisodeWrapper(env, episode_length=t, action_repeat=1))
    keys = jax.random.split(jax.random.PRNGKey(7), n)
    lo, hi = env.ctrl_range
    actions = jax.random.uniform(jax.random.PRNGKey(8), (t, n, 9), minval=lo, maxval=hi)
    vstep = jax.jit(wrapped.step)
    sb = jax.jit(wrapped.reset)(keys)
    for i in range(t):
        np.testing.assert_array_equal(sb.done, np.zeros(n))
        sb = vstep(sb, actions[i])
    assert sb.obs.shape == (n, 27)
    np.testing.assert_array_equal(sb.done, np.ones(n))  # EpisodeWrapper's budget of t steps
    np.testing.assert_array_equal(sb.info["steps"], np.full(n, t))
    for j in (0, 17, 63):
        s = reset(keys[j])
        for i in range(t):
            s = step(s, actions[i, j])
        # Batched and unbatched float32 contact solves round differently; contacts amplify it.
        np.testing.assert_allclose(sb.obs[j], s.obs, rtol=1e-3, atol=3e-3)


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
def test_random_actions_1000_steps_no_nan(env, reset, step):
    lo, hi = np.asarray(env.ctrl_range[0]), np.asarray(env.ctrl_range[1])
    rng = np.random.default_rng(0)
    s = reset(jax.random.PRNGKey(100))
    for i in range(1000):
        # Fresh uniform targets every step: the fingers thrash through the valve's prongs.
        s = step(s, jnp.asarray(rng.uniform(lo, hi), jnp.float32))
        if i % 100 == 99:
            assert np.all(np.isfinite(s.obs)), f"NaN/inf after {i + 1} random steps"
    q = np.asarray(s.pipeline_state.qpos[:9])
    # Joint limits are soft constraints: allow a little penetration, not a runaway.
    assert np.all(q > lo - 0.1) and np.all(q < hi + 0.1)
    assert int(s.info["step"]) == 1000 and float(s.done) == 1.0


def test_done_at_budget(env, reset, step):
    s = reset(jax.random.PRNGKey(0))
    hold = s.obs[:9]
    for i in range(env.config.episode_length):
        assert float(s.done) == 0.0, f"done early, at step {i}"
        s = step(s, hold)
    assert float(s.done) == 1.0 and int(s.info["step"]) == env.config.episode_length


@pytest.mark.slow  # over 1 s warm on a 2-core CPU: kept out of the fast tier
@pytest.mark.parametrize(
    "theta, expected",
    [(math.pi + 0.05, 1.0), (math.pi - 0.05, 1.0), (-math.pi + 0.05, 1.0),
     (3 * math.pi - 0.05, 1.0), (math.pi + 0.2, 0.0), (math.pi - 0.2, 0.0), (0.0, 0.0)],
)
def test_success_detection_on_hand_built_states(env, reset, step, theta, expected):
    s = reset(jax.random.PRNGKey(0))
    data = s.pipeline_state
    data = data.replace(qpos=data.qpos.at[9].set(theta), qvel=jnp.zeros_like(data.qvel))
    s = s.replace(pipeline_state=data, info=dict(s.info, valve_angle=jnp.float32(theta)))
    # Fingers held away from the valve: nothing moves it during the step.
    s = step(s, s.obs[:9])
    assert float(s.metrics["success"]) == expected
    assert float(s.obs[25]) == expected
    assert abs(float(s.metrics["valve_angle"]) - theta) < 1e-3
    assert float(is_success(jnp.float32(theta), math.pi, 0.1)) == expected
    assert abs(float(angle_error(jnp.float32(theta), math.pi))) <= math.pi + 1e-6


def test_model_dimensions(env):
    m = env.mj_model
    assert (m.nq, m.nv, m.nu) == (10, 10, 9)
    for i in range(3):
        for j, lim in enumerate((0.48, math.pi / 3, math.pi / 2)):
            jid = m.joint(f"f{i}_j{j}").id
            np.testing.assert_allclose(m.jnt_range[jid], [-lim, lim], atol=1e-6)
            assert m.jnt_limited[jid]
            aid = m.actuator(f"f{i}_j{j}").id
            np.testing.assert_allclose(m.actuator_ctrlrange[aid], [-lim, lim], atol=1e-6)
            assert m.actuator_gainprm[aid, 0] == pytest.approx(2.0)
            assert m.dof_damping[m.jnt_dofadr[jid]] == pytest.approx(0.1)
            assert m.dof_armature[m.jnt_dofadr[jid]] == pytest.approx(0.001)
        # Link lengths: base->J0, J0->J1, J1->J2 and J2->tip (cap centre + fingertip radius).
        assert -m.body(f"f{i}_l0").pos[2] == pytest.approx(0.01425)
        assert -m.body(f"f{i}_l1").pos[2] == pytest.approx(0.0675)
        assert -m.body(f"f{i}_l2").pos[2] == pytest.approx(0.068)
        tip = -m.site(f"f{i}_tip").pos[2] + m.geom(f"f{i}_tip").size[0]
        assert tip == pytest.approx(0.076)
        base = m.body(f"f{i}_base").pos
        assert math.hypot(base[0], base[1]) == pytest.approx(0.06, abs=1e-6)
    az = [math.atan2(m.body(f"f{i}_base").pos[1], m.body(f"f{i}_base").pos[0]) for i in range(3)]
    np.testing.assert_allclose(np.diff(np.unwrap(az)), [2 * math.pi / 3] * 2, atol=1e-6)
    valve = m.joint("valve")
    assert m.jnt_type[valve.id] == mujoco.mjtJoint.mjJNT_HINGE
    np.testing.assert_allclose(m.jnt_axis[valve.id], [0, 0, 1])
    assert m.dof_damping[m.jnt_dofadr[valve.id]] == pytest.approx(0.1)
    for k in range(3):
        g = m.geom(f"prong{k}")
        assert g.type == mujoco.mjtGeom.mjGEOM_CAPSULE
        np.testing.assert_allclose(g.size[:2], [0.021, 0.035], atol=1e-6)
        assert math.hypot(g.pos[0], g.pos[1]) == pytest.approx(0.038, abs=1e-6)
    assert env.dt == pytest.approx(0.1)  # 10 Hz control


def test_only_explicit_fingertip_prong_pairs(env):
    m = env.mj_model
    assert not m.geom_contype.any() and not m.geom_conaffinity.any()
    pairs = {(m.geom(int(a)).name, m.geom(int(b)).name)
             for a, b in zip(m.pair_geom1, m.pair_geom2, strict=True)}
    assert pairs == {(f"f{i}_tip", f"prong{k}") for i in range(3) for k in range(3)}


def test_bad_config_and_action(env, reset):
    with pytest.raises(ValueError, match="unknown dclaw config"):
        DClawTurn(episode_lenght=10)
    with pytest.raises(ValueError, match="episode_length"):
        DClawTurn(episode_length=-5)
    with pytest.raises(ValueError, match="finger_noise"):
        DClawConfig(finger_noise=-0.1)
    with pytest.raises(ValueError, match="damping_noise"):
        DClawConfig(damping_noise=1.5)
    with pytest.raises(ValueError, match="success_tol"):
        DClawConfig(success_tol=0.0)
    with pytest.raises(ValueError, match="randomize"):
        DClawConfig(randomize="yes")
    s = reset(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"shape \(9,\)"):
        env.step(s, jnp.zeros(8))
    with pytest.raises(ValueError, match=r"shape \(9,\)"):
        env.step(s, jnp.zeros((2, 9)))
    with pytest.raises(ValueError, match="max_reverse|finite"):
        DClawExpertConfig(max_reverse=float("nan"))
    with pytest.raises(ValueError, match="along_miss"):
        DClawExpert(env, DClawExpertConfig(along_miss=0.09, along_outer=0.085))


@pytest.mark.slow
def test_randomization_ranges(env, vreset):
    keys = jax.random.split(jax.random.PRNGKey(5), 64)
    s = vreset(keys)
    cfg = env.config
    dq = np.asarray(s.obs[:, :9]) - np.tile(RESET_POSE, 3)
    assert np.abs(dq).max() <= cfg.finger_noise + 1e-6 and np.abs(dq).max() > 0.5 * cfg.finger_noise
    theta = np.asarray(s.info["valve_angle"])
    assert np.abs(theta).max() <= cfg.valve_noise + 1e-6 and theta.std() > 0.03
    damping = np.asarray(s.info["valve_damping"])
    assert np.all(np.abs(damping / 0.1 - 1) <= cfg.damping_noise + 1e-6)


@pytest.mark.slow
def test_brax_registry_and_no_randomization():
    from brax import envs as brax_envs

    e = brax_envs.get_environment("dclaw_turn", episode_length=3, randomize=False)
    assert isinstance(e, DClawTurn) and e.config.episode_length == 3
    assert isinstance(envs.make("dclaw"), DClawTurn)
    # Brax's training wrappers over the env: test_vmap_and_brax_wrappers_match_loop (full suite).
    r = jax.jit(e.reset)
    a, b = r(jax.random.PRNGKey(1)), r(jax.random.PRNGKey(2))
    # Without randomization every seed starts exactly at the reset pose, valve at 0.
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_allclose(a.obs[:9], np.tile(RESET_POSE, 3), atol=1e-6)
    assert float(a.info["valve_angle"]) == 0.0
    assert float(a.info["valve_damping"]) == pytest.approx(0.1)
    assert a.obs.shape == (27,)


def test_inverse_kinematics_matches_mujoco(env):
    m = env.mj_model
    d = mujoco.MjData(m)
    g = claw_geometry(m)
    rng = np.random.default_rng(0)
    j0 = m.body("f0_l0")
    for _ in range(20):
        q = rng.uniform([-0.4, -0.9, 0.1], [0.4, 0.9, 1.5])
        d.qpos[:] = 0
        d.qpos[:3] = q
        mujoco.mj_kinematics(m, d)
        # Tip relative to J0 in the finger base frame (x out, y tangential, z up).
        base_rot = d.xmat[m.body("f0_base").id].reshape(3, 3)
        j0_pos = d.xpos[j0.id]
        p = base_rot.T @ (d.site_xpos[m.site("f0_tip").id] - j0_pos)
        q_ik = np.asarray(finger_ik(g, jnp.asarray(p, jnp.float32)))
        np.testing.assert_allclose(q_ik, q, atol=2e-3)


@pytest.fixture(scope="module")
def expert_rollouts(env):
    """16 starts with a normal expert and the same 16 with ``miss_grasp=True``, 200 steps."""
    expert = DClawExpert(env)

    def run(key, miss):
        success, _, dev = rollout(env, expert, key, miss, length=T_EPISODE)
        return success, dev

    keys = jax.random.split(jax.random.PRNGKey(2024), 16)
    keys = jnp.concatenate([keys, keys])
    miss = jnp.arange(32) >= 16
    success, dev = jax.jit(jax.vmap(run))(keys, miss)
    return np.asarray(success), np.asarray(dev)


@pytest.mark.slow
def test_expert_succeeds(expert_rollouts):
    success, dev = expert_rollouts[0][:16], expert_rollouts[1][:16]
    assert success[:, -1].mean() >= 15 / 16, f"final success {success[:, -1].mean():.2f}"
    first = np.argmax(success > 0, axis=1) + 1
    assert np.median(first[success[:, -1] > 0]) <= 120, "expert too slow"
    assert not dev.any(), "an unperturbed expert never deviates"


@pytest.mark.slow
def test_expert_recovers_from_missed_grasp(expert_rollouts):
    success, dev = expert_rollouts[0][16:], expert_rollouts[1][16:]
    assert success[:, -1].mean() >= 14 / 16, f"final success {success[:, -1].mean():.2f}"
    n_dev = dev.sum(axis=1)
    # Every episode has a botched stroke (flagged), and it is short: the expert then retries.
    assert np.all(n_dev >= 1) and np.all(n_dev <= 15), n_dev
    # The botched steps come first: none after the episode's first success.
    first = np.argmax(success > 0, axis=1)
    for i in range(16):
        assert not dev[i, first[i]:].any()
    # Missing costs time compared with the same starts without a miss.
    first_normal = np.argmax(expert_rollouts[0][:16] > 0, axis=1)
    assert np.median(first) > np.median(first_normal)


def test_expert_protocol_state(env, reset):
    expert = DClawExpert(env)
    s = reset(jax.random.PRNGKey(0))
    o = expert.init(jax.random.PRNGKey(1), s)
    assert o.phase.dtype == jnp.int32 and int(o.phase) == APPROACH
    assert o.miss_grasp.dtype == jnp.bool_ and not bool(o.miss_grasp)
    a, o2, dev = jax.jit(expert.act)(o, s, jax.random.PRNGKey(2))
    assert a.shape == (9,) and a.dtype == jnp.float32
    assert dev.dtype == jnp.bool_ and dev.shape == ()
    assert jax.tree.structure(o2) == jax.tree.structure(o)
    lo, hi = env.ctrl_range
    assert np.all(a >= lo) and np.all(a <= hi)
    assert expert.action_size == env.action_size


def test_registry_entry(env):
    # The paper judges a run by whether the valve got within pi +- 0.1 within its 200 steps.
    spec = env.spec
    assert (spec.name, spec.short_name, env.success_rule) == ("dclaw_turn", "dclaw", "ever")
    assert env.episode_length == spec.episode_budget == T_EPISODE
    assert isinstance(spec.make_expert(env), DClawExpert)
    assert spec.demo_hold_steps > 0  # the observation holds a success flag


@pytest.mark.slow
def test_random_targets_and_the_expert_reaching_them():
    wide = DClawTurn(target_range=1.5)
    keys = jax.random.split(jax.random.PRNGKey(7), 16)
    s = jax.jit(jax.vmap(wide.reset))(keys)
    target = np.asarray(s.info["target"])
    assert np.all(np.abs(target - math.pi) <= 1.5 + 1e-6) and target.std() > 0.3
    # The observation and the metrics measure against the episode's own target.
    np.testing.assert_allclose(np.asarray(s.obs[:, 18]), target, rtol=1e-6)
    theta = np.asarray(s.info["valve_angle"])
    np.testing.assert_allclose(np.asarray(s.metrics["angle_error"]),
                               np.asarray(angle_error(theta, target)), atol=1e-6)
    # The rest of the reset draws exactly what a fixed-target env's does from the same keys.
    fixed = jax.jit(jax.vmap(DClawTurn().reset))(keys)
    np.testing.assert_array_equal(np.asarray(s.obs[:, :18]), np.asarray(fixed.obs[:, :18]))
    np.testing.assert_array_equal(np.asarray(s.info["valve_damping"]),
                                  np.asarray(fixed.info["valve_damping"]))
    # The scripted expert reads the target from the state and reaches it.
    expert = DClawExpert(wide)
    run = jax.jit(jax.vmap(lambda k: rollout(wide, expert, k, False, length=T_EPISODE)[0]))
    success = np.asarray(run(keys))
    assert success.any(axis=1).mean() >= 15 / 16, f"reached {success.any(axis=1).mean():.2f}"
    with pytest.raises(ValueError, match="target_range"):
        DClawConfig(target_range=4.0)
